"""The VEN's settings as the `[openadr]` section of the common config: read with the rest, absent from every dump
and digest that has none, never in the digest, and a bad value or an unreadable certificate is one line, exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.model.config import Config, ConfigError, load_config, parse_config
from services.cli import main

# The digest of the defaults before `[openadr]` existed: models trained on them stay valid.
DEFAULT_DIGEST = "809c29fdb67e7dd9"


def test_the_section_is_read_with_the_site_and_the_fleet(tmp_path: Path) -> None:
    f = tmp_path / "site.toml"
    f.write_text('[fleet]\nn_evs = 7\n[site]\nmax_kw = 40.0\n\n[openadr]\nopt = "never"\nenergy_margin = 0.3\n'
                 '[openadr.simple_levels]\n1 = 0.6\n[openadr.security]\nsign = false\n')
    cfg = load_config(f)
    assert (cfg.fleet.n_evs, cfg.site.max_kw) == (7, 40.0)
    assert (cfg.openadr.opt, cfg.openadr.energy_margin, cfg.openadr.simple_levels) == ("never", 0.3, {1: 0.6})
    assert cfg.openadr.security.sign is False
    assert cfg.with_fleet_size(3).openadr == cfg.openadr  # survives the dump → parse of the overrides


def test_at_its_defaults_the_section_leaves_the_dump_and_the_digest_as_they_were() -> None:
    cfg = Config()
    assert cfg.digest() == DEFAULT_DIGEST
    assert "openadr" not in cfg.model_dump(mode="json") and "openadr" not in cfg.model_dump()
    limited = parse_config({"site": {"max_kw": 50}, "fleet": {"n_evs": 12}})
    assert limited.digest() == "770b58cc7d85b8db"  # as before the section
    # Set, it is dumped (a run's summary says how its VEN ran) but the digest stays: nothing a model learnt changes.
    ven = parse_config({"openadr": {"opt": "never", "simple_levels": {"1": 0.3}}})
    assert ven.model_dump(mode="json")["openadr"]["opt"] == "never"
    assert ven.digest() == DEFAULT_DIGEST
    assert parse_config(json.loads(json.dumps(ven.model_dump(mode="json")))) == ven


@pytest.mark.parametrize(("section", "needle"), [
    ({"opts": "auto"}, "openadr.opts"),
    ({"opt": "sometimes"}, "openadr.opt"),
    ({"simple_levels": {"7": 0.5}}, "simple_levels: levels 0–3"),
    ({"report_min_s": 10, "report_max_s": 5}, "report_min_s must not exceed"),
    ({"security": {"cert": "ven.pem"}}, "cert and key go together"),
    ({"security": {"cert": "ven.pem", "key": "ven.key"}}, "cert needs ca_file"),
    ({"security": {"vtn_fingerprint": "not-one"}}, "openadr.security.vtn_fingerprint"),
])
def test_a_bad_section_names_what_is_wrong(section: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config({"openadr": section})
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_certificates_are_checked_by_the_ven_not_by_every_service_reading_the_config(tmp_path: Path, capsys) -> None:
    f = tmp_path / "site.toml"
    f.write_text('[openadr.security]\ncert = "/nowhere/ven.pem"\nkey = "/nowhere/ven.key"\n'
                 'ca_file = "/nowhere/ca.pem"\n')
    assert load_config(f).openadr.security.cert == Path("/nowhere/ven.pem")  # the aggregator's host has no key
    with pytest.raises(SystemExit) as exc:
        main(["openadr-ven", "--vtn-url", "https://vtn.example/OpenADR2/Simple/2.0b", "--ven-name", "depot",
              "--config", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("evfleet: error: --config: openadr.security.cert: /nowhere/ven.pem"), err


@pytest.mark.parametrize(("text", "needle"), [
    ('[openadr]\nretry_s = -1\n', "openadr.retry_s"),
    ('[openadr]\nbase_curve = "/nowhere/base.csv"\n', "openadr.base_curve: cannot read the curve file"),
])
def test_the_ven_command_refuses_a_bad_section_in_one_line(tmp_path: Path, capsys, text: str, needle: str) -> None:
    f = tmp_path / "site.toml"
    f.write_text(text)
    with pytest.raises(SystemExit) as exc:
        main(["openadr-ven", "--vtn-url", "http://127.0.0.1:9/OpenADR2/Simple/2.0b", "--ven-name", "depot",
              "--config", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and needle in err[0], err

