"""Bearer-token authentication of the control panel's mutating endpoints.

The token comes from ``TRISYSTEM_TOKEN`` if set, else from ``$TRISYSTEM_HOME/.trisystem/token``; when neither exists
a fresh random token is written to that file (mode 0600) and printed once, so the operator can paste it into the page.
"""

from __future__ import annotations

import os
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

TOKEN_ENV = "TRISYSTEM_TOKEN"
HOME_ENV = "TRISYSTEM_HOME"
MIN_TOKEN_CHARS = 16


def token_path(home: str | os.PathLike[str] | None = None) -> Path:
    """Where the generated token lives: ``<home>/.trisystem/token`` (home defaults to $TRISYSTEM_HOME or the cwd)."""
    base = Path(home) if home is not None else Path(os.environ.get(HOME_ENV) or Path.cwd())
    return base / ".trisystem" / "token"


def _check(token: str, origin: str) -> str:
    token = token.strip()
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"control-panel token from {origin} is too short ({len(token)} chars); "
                         f"use at least {MIN_TOKEN_CHARS}")
    return token


def resolve_token(home: str | os.PathLike[str] | None = None) -> str:
    """The control-panel token: env var, else the token file, else a new one written to the file and printed once."""
    env = os.environ.get(TOKEN_ENV)
    if env:
        return _check(env, f"${TOKEN_ENV}")
    path = token_path(home)
    if path.exists():
        return _check(path.read_text(), str(path))
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    # O_EXCL: two processes starting at once must not hand out different tokens.
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _check(path.read_text(), str(path))
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    print(f"trisystem: generated control-panel token (saved to {path}): {token}", file=sys.stderr, flush=True)
    return token


@dataclass(frozen=True)
class BearerAuth:
    """A FastAPI dependency that accepts exactly one bearer token (constant-time comparison)."""

    token: str

    def __call__(
        self,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(HTTPBearer(auto_error=False))],
    ) -> None:
        if credentials is None or credentials.scheme.lower() != "bearer":
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(credentials.credentials.encode(), self.token.encode()):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid bearer token",
                                headers={"WWW-Authenticate": 'Bearer error="invalid_token"'})
