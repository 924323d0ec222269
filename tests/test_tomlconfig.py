"""tomlconfig: the TOML reading that the planner's and the co-simulation's configs share (read_toml,
DefaultConfig, check_fields). The two CLIs' own tests cover the messages in context."""
from __future__ import annotations

import pytest

from tomlconfig import DefaultConfig, check_fields, read_toml


class Bad(ValueError):
    pass


def test_read_toml_names_the_file_and_the_fault(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[a]\nx = 1\nnames = ["q1"]\n')
    assert read_toml(good, Bad) == {"a": {"x": 1, "names": ["q1"]}}
    broken = tmp_path / "broken.toml"
    broken.write_text("[a]\nx = = 1\n")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x00\x96\xff")
    for path, message in ((tmp_path / "nope.toml", "nope.toml does not exist"),
                          (broken, "broken.toml is not valid TOML: .*line 2"),
                          (binary, "bin.toml is not UTF-8 text, as TOML must be"),
                          (tmp_path, "cannot be read: Is a directory")):
        with pytest.raises(Bad, match=message):
            read_toml(path, Bad)


def test_check_fields_hints_the_closest_known_name():
    check_fields({"degree": 5}, {"degree", "grid"}, "c.toml [vhc]", Bad)
    with pytest.raises(Bad, match=r"^c.toml \[vhc\]: unknown field\(s\) 'degre' \(did you mean 'degree'\?\), 'zz'; "
                                  r"the fields are degree, grid \(d.toml documents each\)$"):
        check_fields({"degre": 5, "zz": 1}, {"degree", "grid"}, "c.toml [vhc]", Bad, "d.toml")
    with pytest.raises(Bad, match=r"c.toml: unknown section\(s\) 'vhx' \(did you mean 'vhc'\?\)"):
        check_fields({"vhx": {}}, {"vhc"}, "c.toml", Bad, kind="section")
    with pytest.raises(Bad, match=r"c.toml \[vhc\] must be a table of fields, got 3"):
        check_fields(3, {"degree"}, "c.toml [vhc]", Bad)


def test_default_config_gives_copies_of_its_values(tmp_path):
    path = tmp_path / "default.toml"
    path.write_text('[vhc]\ndegree = 5\nmargins = [0.1, 0.2]\n')
    defaults = DefaultConfig(path)
    assert defaults.fields("vhc") == {"degree", "margins"}
    margins = defaults.value("vhc", "margins")
    margins.append(9.0)                                   # a caller's change does not reach the default
    assert defaults.value("vhc", "margins") == [0.1, 0.2]
    path.write_text("[vhc\n")                           # read once: later edits do not matter, and a broken
    assert defaults.fields("vhc") == {"degree", "margins"}              # default is the project's bug, raised
    assert defaults.value("vhc", "margins") == [0.1, 0.2]               # as such (below)
    with pytest.raises(RuntimeError, match="default config .*default.toml is not valid TOML"):
        DefaultConfig(path).fields("vhc")
