"""The core options table is the one declaration: docs, config and extractor agree with it."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest

from drivefx_core.config import ExtractorConfig
from drivefx_core.errors import ConfigError
from drivefx_core.extractor import CORE_OPTIONS, DEFAULT_NET_ARCH, DrivefxExtractor
from drivefx_core.options import (
    CONFIG_OPTIONS,
    CORE_OPTION_TABLE,
    DEFAULT_HEAD,
    OPTIONS,
    check_option,
)

DOCS = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
ROW = re.compile(r"^\| `extractor\.(\w+)` \| `([^`]*)` \| (.*) \|$")


def test_docs_configuration_lists_every_core_option_with_its_default_and_meaning():
    rows = {m.group(1): (m.group(2), m.group(3))
            for m in map(ROW.match, DOCS.read_text(encoding="utf-8").splitlines()) if m}
    for o in CORE_OPTION_TABLE:
        assert o.name in rows, f"docs/configuration.md has no row for extractor.{o.name}"
        assert rows[o.name] == (json.dumps(o.default), o.doc), o.name


def test_config_and_extractor_read_the_table():
    fields = {f.name: f.default for f in dataclasses.fields(ExtractorConfig) if f.name != "options"}
    assert fields == {n: OPTIONS[n].default for n in CONFIG_OPTIONS}
    assert CORE_OPTIONS == tuple(o.name for o in CORE_OPTION_TABLE)
    assert DEFAULT_NET_ARCH == {"pi": list(DEFAULT_HEAD), "vf": list(DEFAULT_HEAD)}
    import inspect

    sig = inspect.signature(DrivefxExtractor.__init__).parameters
    for o in CORE_OPTION_TABLE:
        if o.name in sig:
            assert sig[o.name].default == o.default, o.name


@pytest.mark.parametrize("name,bad", [("features_dim", 0), ("norm", "batch"), ("precision", "fp16"),
                                      ("channels_last", "yes"), ("compile", "auto"), ("fused_adam", 1.5)])
def test_validators_refuse_bad_values_in_one_line(name, bad):
    with pytest.raises(ConfigError, match=name) as info:
        check_option(name, bad)
    assert "\n" not in str(info.value)
    check_option(name, OPTIONS[name].default)
