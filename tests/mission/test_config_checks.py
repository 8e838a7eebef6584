"""Config values are checked at load, naming the field: every numeric field's range, the
Zenoh endpoints, the vehicle id and prefix, the vehicle URL."""

from __future__ import annotations

import dataclasses

import pytest

from mission.config import (
    _RANGES,
    ConfigError,
    ServiceConfig,
    apply_overrides,
    check_endpoint,
    config_from_dict,
    documented_fields,
    zenoh_config_json,
)

#: Numeric fields whose bounds (upper ones too) ServiceConfig.validate checks on its own.
_BOUNDED_ELSEWHERE = {"mission.low_battery", "journal.keep_scenes", "journal.prune_every"}


def _numeric_fields():
    return [name for name, default, _ in documented_fields()
            if isinstance(default, (int, float)) and not isinstance(default, bool)]


def test_every_numeric_field_has_a_range():
    covered = {r[0] for r in _RANGES} | _BOUNDED_ELSEWHERE
    missing = [name for name in _numeric_fields() if name not in covered]
    assert not missing, f"numeric config fields with no range check: {missing}"
    assert len(_numeric_fields()) >= 15


def _bad_values(low, strict, integer):
    bad = [low - 1] + ([low] if strict else [])
    return bad if integer else bad + [float("nan"), float("inf"), float("-inf")]


@pytest.mark.parametrize("where, low, strict", [(r[0], r[1], r[2]) for r in _RANGES], ids=[r[0] for r in _RANGES])
def test_out_of_range_values_are_refused_naming_the_field(where, low, strict):
    section, name = where.split(".")
    integer = isinstance(getattr(getattr(ServiceConfig(), section), name), int)
    for value in _bad_values(low, strict, integer):
        with pytest.raises(ConfigError) as err:
            config_from_dict({section: {name: value}})
        text = str(err.value)
        assert text.startswith(f"{where}: ") and repr(value) in text, text
    # the bound itself is fine when not strict, and a value above it always
    config_from_dict({section: {name: low if not strict else low + 1}})


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 2.5])
def test_an_integer_field_refuses_a_number_that_is_not_whole(value):
    with pytest.raises(ConfigError, match=r"^zenoh.lease_ms: must be a whole number"):
        config_from_dict({"zenoh": {"lease_ms": value}})


@pytest.mark.parametrize("field, value", [
    ("mission.low_battery", 1.0), ("mission.low_battery", -0.1), ("journal.keep_scenes", 0),
    ("journal.prune_every", 0), ("planner.time_limit", 3601),
])
def test_bounded_fields_are_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"^{field}: "):
        apply_overrides(ServiceConfig(), [f"{field}={value}"])


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "udp/127.0.0.1:7447", "tls/localhost:7447", "quic/127.0.0.1:1", "ws/127.0.0.1:65535",
    "tcp/[::1]:7447", "unixsock-stream//tmp/zenoh.sock", "tcp/127.0.0.1:7447?iface=lo", "tls/127.0.0.1:7447#x=1",
])
def test_good_endpoints_pass(endpoint):
    assert check_endpoint(endpoint, "zenoh.listen") == endpoint


@pytest.mark.parametrize("endpoint, why", [
    ("localhost:7447", "not a Zenoh endpoint"), ("http/127.0.0.1:80", "not a Zenoh endpoint"),
    ("tcp/127.0.0.1", "needs HOST:PORT"), ("tcp/:7447", "needs HOST:PORT"), ("tcp/127.0.0.1:0", "1..65535"),
    ("tcp/127.0.0.1:65536", "1..65535"), ("tcp/127.0.0.1:x", "1..65535"), ("tcp/[::1:7447", "needs HOST:PORT"),
    ("unixsock-stream/", "socket path"), (7447, "must be a string"),
])
def test_bad_endpoints_are_refused_naming_the_field_and_value(endpoint, why):
    with pytest.raises(ConfigError) as err:
        check_endpoint(endpoint, "zenoh.connect")
    text = str(err.value)
    assert text.startswith("zenoh.connect: ") and why in text and repr(endpoint) in text, text


def test_the_session_builder_refuses_a_bad_endpoint_before_zenoh():
    with pytest.raises(ConfigError, match="zenoh.connect: 'localhost:7447'"):
        zenoh_config_json(ServiceConfig().zenoh, connect=["localhost:7447"])


@pytest.mark.parametrize("where, value", [
    ("vehicle.id", "a*"), ("vehicle.id", "a$b"), ("vehicle.id", "a?"), ("vehicle.id", "#1"), ("vehicle.id", "a/b"),
    ("vehicle.id", ""), ("vehicle.id", " v1"), ("zenoh.prefix", "vantage/*/"), ("zenoh.prefix", "a//b"),
    ("vehicle.url", "bogus://x"), ("vehicle.url", "udp://127.0.0.1:14540"), ("vehicle.url", "udpin://127.0.0.1"),
])
def test_key_chunks_and_urls_are_checked_at_load(where, value):
    section, name = where.split(".")
    with pytest.raises(ConfigError) as err:
        config_from_dict({section: {name: value}})
    assert str(err.value).startswith(f"{where}") and repr(value) in str(err.value), str(err.value)


def test_the_defaults_pass_every_check():
    cfg = ServiceConfig().validate()
    assert dataclasses.asdict(cfg)["vehicle"]["id"] == "vehicle1"
    config_from_dict({"zenoh": {"prefix": "site/vehicle-7/"}, "vehicle": {"url": "serial:///dev/ttyACM0:57600"}})
