"""A secure run's credentials file (common/credentials.py)."""

import os

import pytest

from common.credentials import CredentialsError, read_password, write_credentials


def test_one_private_password_per_identity(tmp_path):
    path = write_credentials(tmp_path / "credentials", ["world", "driver-0", "driver-1", "world"])
    assert oct(os.stat(path).st_mode & 0o777) == "0o600"
    lines = path.read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["world", "driver-0", "driver-1"]
    passwords = {read_password(path, who) for who in ("world", "driver-0", "driver-1")}
    assert len(passwords) == 3 and all(len(p) >= 32 for p in passwords)
    again = write_credentials(tmp_path / "other", ["world"])
    assert read_password(again, "world") not in passwords  # fresh per run
    with pytest.raises(FileExistsError):  # never overwrites a run's file
        write_credentials(path, ["world"])


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o666])
def test_a_file_others_may_read_is_refused(tmp_path, mode):
    path = write_credentials(tmp_path / "credentials", ["world"])
    path.chmod(mode)
    with pytest.raises(CredentialsError, match=rf"{path}: the credentials file is readable by others"):
        read_password(path, "world")


def test_no_line_or_no_file_names_the_file(tmp_path):
    path = write_credentials(tmp_path / "credentials", ["world"])
    with pytest.raises(CredentialsError, match=rf"{path}: no credentials for 'tracker'"):
        read_password(path, "tracker")
    with pytest.raises(CredentialsError, match="cannot read"):
        read_password(tmp_path / "missing", "world")
