"""Sub-commands of the `follower` command line; each module has `register(subparsers)`."""
