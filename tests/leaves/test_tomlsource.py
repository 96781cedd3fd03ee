import pytest

from mocapd.tomlsource import TomlDocument, TomlError

TEXT = """\
# rig
[daemon]
rate = 120

[[device]]
name = "flock"
[device.transport]
port = "/dev/ttyUSB0"

[[device]]
name = "fastrak"
transport.port = 5
"""


def test_errors_name_file_line_and_key():
    doc = TomlDocument(TEXT, "rig.toml")
    devices = list(doc.root().sections("device"))
    assert devices[0].section("transport").get("port", str) == "/dev/ttyUSB0"
    with pytest.raises(TomlError) as info:
        devices[1].section("transport").get("port", str)
    err = info.value
    assert (err.file, err.line, err.key) == ("rig.toml", 12, "device[1].transport.port")
    assert "must be a string" in str(err) and str(err).startswith("rig.toml:12:")


def test_missing_key_points_at_its_table():
    doc = TomlDocument(TEXT, "rig.toml")
    with pytest.raises(TomlError) as info:
        doc.root().section("daemon").get("publish", str)
    assert info.value.line == 2 and info.value.key == "daemon.publish"


def test_ranges_choices_and_unknown_keys():
    doc = TomlDocument(TEXT, "rig.toml")
    daemon = doc.root().section("daemon")
    with pytest.raises(TomlError, match=r"rig.toml:3: daemon.rate: must be <= 100"):
        daemon.get("rate", float, maximum=100)
    assert daemon.get("rate", float) == 120.0
    with pytest.raises(TomlError, match="one of"):
        daemon.get("rate", int, choices=(60, 100))
    doc2 = TomlDocument("[daemon]\nrat = 1\n", "x.toml")
    section = doc2.root().section("daemon")
    section.get("rate", float, 120.0)
    with pytest.raises(TomlError, match=r"x.toml:2: daemon.rat: unknown key"):
        section.reject_unknown()


def test_syntax_error_has_line():
    with pytest.raises(TomlError) as info:
        TomlDocument("[a]\nb = = 1\n", "bad.toml")
    assert info.value.line == 2 and info.value.file == "bad.toml"


def test_booleans_are_not_integers():
    doc = TomlDocument("n = true\n", "x.toml")
    with pytest.raises(TomlError, match="integer"):
        doc.root().get("n", int)
