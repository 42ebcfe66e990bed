"""Bad input of a command: one line naming the file or flag, field and reason; exit 2."""


class InputError(Exception):
    pass
