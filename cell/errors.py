"""Errors meant for a person: the CLI prints the message and exits with the status, never a traceback."""


class UserError(Exception):
    def __init__(self, message: str, status: int = 1):
        super().__init__(message)
        self.status = status
