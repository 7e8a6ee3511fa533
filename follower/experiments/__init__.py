"""The paper's experiments: R² per control variable, the training-size sweep, closed-loop flights."""

# Every experiment writes the command line that made its outputs into its folder under this name
# (follower.commands.experiments), for `experiments report` to show beside them.
COMMAND_FILE = "command.txt"
