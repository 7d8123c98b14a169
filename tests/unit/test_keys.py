"""mTLS keys (common/keys.py): what `flexform keys init` makes, and what the supervisor refuses
before it starts anything."""

import datetime as dt

import pytest

from common.credentials import CredentialsError
from common.keys import check, init

WHO = ["router", "world", "driver-0"]


@pytest.fixture()
def keys(tmp_path):
    init(tmp_path / "k", WHO)
    return tmp_path / "k"


def test_a_ca_and_a_private_key_and_certificate_per_identity(keys):
    check(keys, WHO)
    for who in [*WHO, "ca"]:
        assert (keys / f"{who}.key").stat().st_mode & 0o777 == 0o600
        assert (keys / f"{who}.crt").is_file()
    ca = (keys / "ca.crt").read_bytes()
    init(keys, ["tracker"])  # more identities later: the same CA
    assert (keys / "ca.crt").read_bytes() == ca
    check(keys, [*WHO, "tracker"])


def test_missing_foreign_misnamed_and_shared_are_refused(keys, tmp_path):
    with pytest.raises(CredentialsError, match=r"tracker\.crt: no usable certificate for 'tracker'"):
        check(keys, ["tracker"])
    init(tmp_path / "other", ["world"])  # another CA's certificate for world
    for ext in ("crt", "key"):
        (keys / f"world.{ext}").write_bytes((tmp_path / "other" / f"world.{ext}").read_bytes())
    with pytest.raises(CredentialsError, match=r"world\.crt: not signed by .*ca\.crt"):
        check(keys, ["world"])
    (keys / "world.crt").write_bytes((keys / "driver-0.crt").read_bytes())  # driver-0's, named world
    with pytest.raises(CredentialsError, match=r"world\.crt: common name \['driver-0'\], expected \['world'\]"):
        check(keys, ["world"])
    (keys / "driver-0.key").chmod(0o644)
    with pytest.raises(CredentialsError, match=r"driver-0\.key: the credentials file is readable by others"):
        check(keys, ["driver-0"])
    with pytest.raises(CredentialsError, match=r"ca\.crt: no usable CA certificate"):
        check(tmp_path / "nowhere", ["world"])


def test_an_expired_certificate_is_refused(keys, monkeypatch):
    import common.keys as mod

    real = dt.datetime

    class Later(real):
        @classmethod
        def now(cls, tz=None):
            return real.now(tz) + dt.timedelta(days=400)

    monkeypatch.setattr(mod.dt, "datetime", Later)
    with pytest.raises(CredentialsError, match=r"router\.crt: valid \d{4}-\d\d-\d\d to \d{4}-\d\d-\d\d, not now"):
        check(keys, ["router"])
