"""``mocapd record --bvh``: the issue's spelling of posture recording."""

from mocapd.cli.main import main
from mocapd.io.bvh import read_bvh
from tests.test_record_bvh import DaemonLikePublisher


def test_record_bvh_mode_writes_the_published_postures(tmp_path, capsys):
    publisher = DaemonLikePublisher()
    try:
        out = tmp_path / "take.bvh"
        rc = main(["record", "--bvh", str(out), "--agent", "alice", "--endpoint",
                   publisher.endpoint, "--seconds", "0.8"])
    finally:
        publisher.close()
    assert rc == 0
    clip = read_bvh(out)
    assert clip.n_frames > 10
    assert "frames of alice" in capsys.readouterr().err


def test_record_modes_are_not_mixed(tmp_path, capsys):
    assert main(["record", "--bvh", str(tmp_path / "x.bvh")]) == 2
    assert "--agent" in capsys.readouterr().err
    assert main(["record", "--bvh", str(tmp_path / "x.bvh"), "--agent", "a",
                 "--device", "flock"]) == 2
    assert "does not take --device" in capsys.readouterr().err
    assert main(["record", "--device", "flock"]) == 2
    assert "--out" in capsys.readouterr().err
