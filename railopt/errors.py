"""Errors that reach the user as one line and a non-zero exit status."""

from __future__ import annotations


class RailoptError(Exception):
    """Base class: its message is shown to the user as is, on one line."""

    exit_status = 1


class BatchError(RailoptError):
    """A batch (or another input file) is malformed: exit status 2."""

    exit_status = 2

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class InputError(RailoptError):
    """A command-line or scenario input is unusable: exit status 2."""

    exit_status = 2


class SolverError(RailoptError):
    """A solver did not converge: exit status 3."""

    exit_status = 3
