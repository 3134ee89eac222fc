"""The command line's error for bad input: `jaxego.cli.main` prints it on one line, exit 2."""


class CommandError(Exception):
    """A command's input is wrong (a file, an option): one line on stderr, exit status 2."""
