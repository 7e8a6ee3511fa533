"""The paper's experiments: R² per control variable, the training-size sweep, closed-loop flights."""
