"""Issue 23.6: a missing, unreadable or malformed signing key file is a configuration error (exit 2) that names
the path and the fix, raised before any link opens (no socket, no flight log)."""

from __future__ import annotations

import os
import random

import pytest

from agent.adapters.mavlink_link import load_signing_key
from agent.cli.agent import main
from agent.core.errors import ConfigError


def _config(tmp_path, key_path) -> str:
    p = tmp_path / "agent.toml"
    p.write_text(f'[link]\nsigning_key_file = "{key_path}"\nrequire_signing = true\n')
    return str(p)


def _bad_keys(tmp_path):
    rng = random.Random(6)
    d = tmp_path / "keys"
    d.mkdir()
    (d / "truncated.key").write_text(rng.randbytes(32).hex()[:63] + "\n")
    (d / "typo.key").write_text(rng.randbytes(32).hex()[:63] + "g\n")
    (d / "binary.key").write_bytes(b"\xff\xfe" + rng.randbytes(29))
    (d / "empty.key").write_text("\n")
    (d / "adir.key").mkdir()
    return {"missing": (d / "nope.key", "no such file"), "directory": (d / "adir.key", "is a directory"),
            "empty": (d / "empty.key", "empty"), "truncated": (d / "truncated.key", "63 hex digits"),
            "typo": (d / "typo.key", "not all hex digits"), "binary": (d / "binary.key", "binary")}


@pytest.mark.parametrize("case", ["missing", "directory", "empty", "truncated", "typo", "binary"])
def test_a_bad_signing_key_file_is_exit_2_before_the_link_opens(tmp_path, capsys, case):
    path, why = _bad_keys(tmp_path)[case]
    flight_log = tmp_path / "flight.jsonl"
    rc = main(["--config", _config(tmp_path, path), "--fleet", "", "--mavlink", "udpin:127.0.0.1:0", "--quiet",
               "--flight-log", str(flight_log), "--connect-timeout-s", "1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(path) in err and why in err and "ewr keys generate" in err, err
    assert not flight_log.exists()          # nothing started: no link, no flight log


def test_an_unreadable_key_file_names_the_fix(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads a mode-000 file")
    p = tmp_path / "k.key"
    p.write_text(random.Random(1).randbytes(32).hex())
    p.chmod(0)
    with pytest.raises(ConfigError, match="not readable"):
        load_signing_key(p)


def test_good_key_files_still_load(tmp_path):
    key = random.Random(2).randbytes(32)
    (tmp_path / "hex").write_text(key.hex() + "\n")
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "phrase").write_text("correct horse battery staple\n")
    assert load_signing_key(tmp_path / "hex") == key and load_signing_key(tmp_path / "raw") == key
    assert len(load_signing_key(tmp_path / "phrase")) == 32


def test_ewr_keys_provision_with_a_missing_key_is_a_config_error(tmp_path):
    from agent.cli.keys import main as keys_main

    with pytest.raises(ConfigError, match="no such file"):
        keys_main(["provision", "--key", str(tmp_path / "nope.key"), "--mavlink", "udpout:127.0.0.1:9"])
