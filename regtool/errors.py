"""regtool's exception types."""


class InputError(ValueError):
    """Bad user input: the message names the field and what was expected."""
