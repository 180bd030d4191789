"""``trisystem.tls``: the ``--tls-*`` flags and ``TRISYSTEM_TLS_*`` variables become one checked ``TLSConfig``, and
every command refuses a bad one at start-up, naming the flag or file."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from trisystem import cli, tls


def parse(argv: list[str], *, server: bool = True) -> tls.TLSConfig | None:
    parser = argparse.ArgumentParser()
    tls.add_arguments(parser, server=server)
    return tls.from_args(parser.parse_args(argv), server=server)


@pytest.fixture(autouse=True)
def no_tls_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in tls.ENV.values():
        monkeypatch.delenv(name, raising=False)


def test_no_flags_is_plaintext() -> None:
    assert parse([]) is None
    assert parse([], server=False) is None


def test_flags_round_trip(pki) -> None:
    for config in (pki.server("brain"), pki.server("brain", mutual=False)):
        assert parse(config.flags()) == config
    assert parse(pki.client("twin-0").flags(), server=False) == pki.client("twin-0")
    assert parse(pki.anonymous().flags(), server=False) == pki.anonymous()


def test_the_environment_gives_the_defaults(pki, monkeypatch: pytest.MonkeyPatch) -> None:
    config = pki.server("critic")
    monkeypatch.setenv(tls.ENV["ca"], str(config.ca))
    monkeypatch.setenv(tls.ENV["cert"], str(config.cert))
    monkeypatch.setenv(tls.ENV["key"], str(config.key))
    monkeypatch.setenv(tls.ENV["mutual"], "true")
    assert parse([]) == config
    assert parse(["--no-tls-mutual"]) == pki.server("critic", mutual=False)
    monkeypatch.setenv(tls.ENV["mutual"], "sometimes")
    with pytest.raises(ValueError, match="TRISYSTEM_TLS_MUTUAL='sometimes'"):
        parse([])


@pytest.mark.parametrize(("argv", "message"), [
    (["--tls-cert", "{dir}/brain.pem", "--tls-key", "{dir}/brain.key"], "need --tls-ca"),
    (["--tls-mutual"], "need --tls-ca"),
    (["--tls-ca", "{dir}/ca.pem", "--tls-cert", "{dir}/brain.pem"], "--tls-cert and --tls-key go together"),
    (["--tls-ca", "{dir}/ca.pem"], "a server needs its certificate and key"),
    (["--tls-ca", "{dir}/nope.pem", "--tls-cert", "{dir}/brain.pem", "--tls-key", "{dir}/brain.key"],
     "TLS CA certificate not found: .*nope.pem"),
    (["--tls-ca", "{dir}/ca.pem", "--tls-cert", "{dir}/brain.pem", "--tls-key", "{dir}/critic.key"],
     "cannot use certificate .*brain.pem with key .*critic.key"),
])
def test_bad_settings_name_the_problem(pki, argv: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse([a.format(dir=pki.dir) for a in argv])


@pytest.mark.parametrize(("command", "message"), [
    (["serve", "brain"], "a server needs its certificate and key"),
    (["orchestrator"], "a server needs its certificate and key"),
    (["agent"], "TLS CA certificate not found: "),
])
def test_commands_refuse_bad_tls_settings_at_start(command: list[str], message: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str],
                                                  caplog: pytest.LogCaptureFixture) -> None:
    assert cli.main([*command, "--tls-ca", str(tmp_path / "ca.pem")]) == 2
    assert message in capsys.readouterr().err + caplog.text
