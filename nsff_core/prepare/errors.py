"""The one error a prepare run raises: which stage failed, why, and what the user can do about it."""
from __future__ import annotations


class PrepareError(Exception):
    """A prepare stage could not go on.

    `code` is a stable machine-readable name (the service maps it to its API error codes);
    the message reads: "prepare failed at <stage>: <cause> -- <hint>".
    """

    def __init__(self, stage: str, code: str, cause: str, hint: str):
        self.stage, self.code, self.cause, self.hint = stage, code, cause, hint
        super().__init__(f"prepare failed at {stage}: {cause} -- {hint}")

    def to_json(self) -> dict:
        return {"stage": self.stage, "code": self.code, "cause": self.cause, "hint": self.hint}
