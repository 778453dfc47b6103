"""The piece as a whole: the `kites` command and its subcommands."""
