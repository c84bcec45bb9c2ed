"""Domain errors of the service; the app maps them to HTTP status codes at the edge."""

from __future__ import annotations


class BadInputError(ValueError):
    """A request that cannot be applied (→ 422); ``loc`` names the field at fault."""

    def __init__(self, loc: tuple | list | str, message: str):
        self.loc = tuple(loc) if isinstance(loc, tuple | list) else (loc,)
        self.message = message
        super().__init__(f"{'.'.join(str(p) for p in self.loc)}: {message}")

    def detail(self) -> list[dict]:
        return [{"loc": ["body", *self.loc], "msg": self.message, "type": "value_error"}]


class SlotConflictError(RuntimeError):
    """A slot that was already answered with another body, or an older slot (→ 409)."""


class PlantNotFoundError(KeyError):
    """No plant with that id (→ 404)."""

    def __str__(self) -> str:
        return f"no plant '{self.args[0]}': create it with PUT /v1/plants/{self.args[0]}"
