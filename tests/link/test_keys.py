"""Link keys: their files (mode 0600, refused when others may read them), the observer key, keygen."""

from __future__ import annotations

import os
import stat

import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.errors import ConfigError
from dualtwin.link.keys import (
    KEY_BYTES,
    KeyRole,
    LinkKey,
    generate_key,
    key_id_of,
    load_key_file,
    observer_key,
    write_key_file,
)


def mode_of(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_a_written_key_file_is_mode_0600_and_loads_back_the_same_key(tmp_path):
    key = generate_key()
    path = tmp_path / "link.key"
    old_umask = os.umask(0)  # even a permissive umask must not widen the file
    try:
        write_key_file(path, key)
    finally:
        os.umask(old_umask)
    assert mode_of(path) == 0o600
    assert load_key_file(path) == key
    text = path.read_text()
    assert text.splitlines()[0] == "dualtwin-link-key 1"
    assert f"id {key.key_id.hex()}" in text


def test_writing_refuses_to_replace_a_key_unless_asked(tmp_path):
    path = tmp_path / "link.key"
    first, second = generate_key(), generate_key()
    write_key_file(path, first)
    with pytest.raises(ConfigError, match="--force"):
        write_key_file(path, second)
    assert load_key_file(path) == first
    write_key_file(path, second, overwrite=True)
    assert load_key_file(path) == second
    assert mode_of(path) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.key"]  # no temporary file left


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o644])
def test_a_key_file_its_group_or_others_may_read_or_change_is_refused_with_what_to_do(tmp_path, mode):
    path = tmp_path / "link.key"
    write_key_file(path, generate_key())
    os.chmod(path, mode)
    with pytest.raises(ConfigError, match=f"mode {mode:04o}") as info:
        load_key_file(path)
    assert f"chmod 600 {path}" in str(info.value)


def test_a_missing_key_file_says_how_to_make_one(tmp_path):
    with pytest.raises(ConfigError, match="dualtwin keygen --out"):
        load_key_file(tmp_path / "nothing.key")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "first line"),
        ("not a key\n", "first line"),
        ("dualtwin-link-key 1\nrole operator\n", "lacks id, secret"),
        ("dualtwin-link-key 1\nrole pilot\nid 00000000\nsecret " + "00" * 32 + "\n", "pilot"),
        ("dualtwin-link-key 1\nrole operator\nid 00000000\nsecret zz\n", "hex"),
        ("dualtwin-link-key 1\nrole operator\nid 00000000\nsecret " + "00" * 31 + "\n", "64 hex digits"),
        ("dualtwin-link-key 1\nrole operator\nid 00000000\nsecret " + "00" * 32 + "\n", "does not match"),
        ("dualtwin-link-key 1\nrole operator\nrole operator\n", "once each"),
    ],
)
def test_a_malformed_key_file_is_refused_clearly(tmp_path, text, match):
    path = tmp_path / "bad.key"
    path.write_text(text)
    os.chmod(path, 0o600)
    with pytest.raises(ConfigError, match=match):
        load_key_file(path)


def test_non_ascii_bytes_are_a_malformed_file(tmp_path):
    path = tmp_path / "bad.key"
    path.write_bytes(b"\xff\xfe")
    os.chmod(path, 0o600)
    with pytest.raises(ConfigError, match="not ASCII"):
        load_key_file(path)


def test_the_observer_key_is_derived_one_way_and_differs_from_the_operator_key():
    operator = LinkKey(secret=bytes(range(KEY_BYTES)), role=KeyRole.OPERATOR)
    observer = observer_key(operator)
    assert observer.role is KeyRole.OBSERVER
    assert observer == observer_key(operator)  # the remote derives the same one
    assert observer.secret != operator.secret and observer.key_id != operator.key_id
    assert observer.key_id == key_id_of(observer.secret)
    with pytest.raises(ConfigError, match="observer key"):
        observer_key(observer)


def test_a_key_never_shows_its_secret():
    key = generate_key()
    assert key.secret.hex() not in repr(key) and key.key_id.hex() in repr(key)


runner = CliRunner()


def test_keygen_writes_an_operator_key_and_says_what_to_do_with_it(tmp_path):
    path = tmp_path / "link.key"
    result = runner.invoke(app, ["keygen", "--out", str(path)])
    assert result.exit_code == 0, result.output
    key = load_key_file(path)
    assert key.role is KeyRole.OPERATOR
    assert key.key_id.hex() in result.output and "--key" in result.output
    assert mode_of(path) == 0o600
    again = runner.invoke(app, ["keygen", "--out", str(path)])
    assert again.exit_code == 2 and "--force" in again.output
    assert load_key_file(path) == key
    forced = runner.invoke(app, ["keygen", "--out", str(path), "--force"])
    assert forced.exit_code == 0 and load_key_file(path) != key


def test_keygen_observer_derives_from_the_operator_key(tmp_path):
    operator_path, observer_path = tmp_path / "op.key", tmp_path / "obs.key"
    assert runner.invoke(app, ["keygen", "--out", str(operator_path)]).exit_code == 0
    result = runner.invoke(
        app, ["keygen", "--out", str(observer_path), "--observer", "--from", str(operator_path)]
    )
    assert result.exit_code == 0, result.output
    assert load_key_file(observer_path) == observer_key(load_key_file(operator_path))
    lonely = runner.invoke(app, ["keygen", "--out", str(tmp_path / "x.key"), "--observer"])
    assert lonely.exit_code == 2 and "--from" in lonely.output


def test_a_directory_in_the_way_is_a_clear_error(tmp_path):
    (tmp_path / "dir.key").mkdir()
    with pytest.raises(ConfigError, match="cannot replace"):
        write_key_file(tmp_path / "dir.key", generate_key(), overwrite=True)
    with pytest.raises(ConfigError, match="not a regular file|cannot open"):
        load_key_file(tmp_path / "dir.key")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.key"]
