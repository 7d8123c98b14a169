"""A secure run's credentials: one random password per identity, in one file of the run folder.

The supervisor writes ``<run>/credentials`` (mode 0600, ``user:password`` per line: the format
of Zenoh's usrpwd dictionary file, which the router reads as is) before it starts anything;
each process reads its own line. A password is never printed, logged or put in stack.json. A
file that others may read is refused: whoever can read it can be any process of the run.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

from common.topics import validate_service

FILE_NAME = "credentials"


class CredentialsError(ValueError):
    """A credentials file that cannot be used: the message names the file and why."""


def write_credentials(path: Path, identities: Iterable[str]) -> Path:
    """A new file (never an existing one) with a fresh password for each identity; mode 0600."""
    names = list(dict.fromkeys(validate_service(i) for i in identities))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(f"{name}:{secrets.token_urlsafe(24)}\n" for name in names)
    return path


def check_private(path: Path) -> None:
    """CredentialsError unless ``path`` is a regular file only its owner may read or write."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise CredentialsError(f"{path}: cannot read the credentials file ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise CredentialsError(f"{path}: the credentials file is not a regular file")
    if st.st_mode & 0o077:
        raise CredentialsError(f"{path}: the credentials file is readable by others "
                               f"(mode {stat.S_IMODE(st.st_mode):04o}; chmod 600 it)")


def read_password(path: Path, identity: str) -> str:
    """The password of ``identity`` in a private credentials file (CredentialsError otherwise)."""
    check_private(path)
    for line in Path(path).read_text().splitlines():
        name, sep, password = line.partition(":")
        if sep and name == identity and password:
            return password
    raise CredentialsError(f"{path}: no credentials for {identity!r}")


def run_login(run_dir: Path | None) -> dict:
    """How a tool joining a run logs in (Bus keyword arguments): for a secure run (its
    stack.json says so) the secure profile, the router's endpoint and the run's credentials
    file or key folder; for any other run nothing."""
    try:
        info = json.loads((Path(run_dir) / "stack.json").read_text()) if run_dir is not None else {}
    except (OSError, ValueError):
        info = {}
    security = info.get("security", "none")
    if security == "usrpwd":
        return {"profile": "secure", "connect": [info["connect"]], "credentials": Path(run_dir) / FILE_NAME}
    if security == "mtls":
        return {"profile": "secure", "connect": [info["connect"]], "keys": info["keys"]}
    return {}
