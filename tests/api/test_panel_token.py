"""The control-panel token: from the env var, from the file, or generated once, saved 0600 and printed once."""

from __future__ import annotations

import stat

import pytest

from orchestrator.api.auth import TOKEN_ENV, resolve_token, token_path


def test_env_var_wins_over_the_file(tmp_path, monkeypatch):
    token_path(tmp_path).parent.mkdir(parents=True)
    token_path(tmp_path).write_text("from-the-file-0123456789\n")
    monkeypatch.setenv(TOKEN_ENV, "from-the-env-0123456789")
    assert resolve_token(tmp_path) == "from-the-env-0123456789"


def test_file_is_read_when_no_env_var(tmp_path, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    token_path(tmp_path).parent.mkdir(parents=True)
    token_path(tmp_path).write_text("  from-the-file-0123456789\n")
    assert resolve_token(tmp_path) == "from-the-file-0123456789"


def test_generated_once_saved_private_and_printed_once(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    first = resolve_token(tmp_path)
    printed = capsys.readouterr().err
    assert first in printed and str(token_path(tmp_path)) in printed
    assert len(first) >= 32
    mode = stat.S_IMODE(token_path(tmp_path).stat().st_mode)
    assert mode == 0o600, oct(mode)
    assert resolve_token(tmp_path) == first
    assert first not in capsys.readouterr().err, "the token must be printed only when it is generated"


def test_home_env_var_picks_the_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("TRISYSTEM_HOME", str(tmp_path))
    assert token_path() == tmp_path / ".trisystem" / "token"


@pytest.mark.parametrize("bad", ["short", "   padded-short   "])
def test_short_tokens_are_refused(tmp_path, monkeypatch, bad):
    monkeypatch.setenv(TOKEN_ENV, bad)
    with pytest.raises(ValueError, match="too short"):
        resolve_token(tmp_path)
