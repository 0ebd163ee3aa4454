"""Every kind of file a command reads, cut short: one line of ours, exit 1, nothing lost.

The audit behind this table: each session file (JSON, JSON Lines, NPZ, PLY, PNG, the
light-field container, the rig file, the manifest) cut to half its length and read by
each command that reads it. The command must stop with exit code 1 and exactly one
error line, ours, naming the file; no traceback, and no line of libpng's or OpenCV's
beside it. Progress lines (``stage: n/m ...``) may precede the error. The subdivision
(``subdiv.npz``) and the cut-short plan of a partial capture have tests of their own
(``test_files.py``, below), as their readers need a session in another state.
"""

from __future__ import annotations

import pytest

from capture._cli import main as capture_main
from estimate._cli import main as estimate_main
from reconstruct._cli import main as reconstruct_main
from render._cli import main as render_main
from render._viewer import main as view_main
from tests.faults.conftest import ESTIMATE_ARGS, assert_nothing_lost, manifest, snapshot

RUN = "estimate/pfa-q1-l0.3-s4-px4-b100-r2-gt"

# (file cut short, command, its arguments after SESSION, what the message must say)
CASES = [
    ("session.json", reconstruct_main, ["merge", "--force"], "session.json"),
    ("session.json", estimate_main, ESTIMATE_ARGS, "session.json"),
    ("session.json", render_main, ["report"], "session.json"),
    ("rig.toml", capture_main, ["--rig", "{root}/rig.toml", "--resume"], "rig.toml"),
    ("capture/scans.jsonl", reconstruct_main, ["register", "--force"], "scans.jsonl"),
    ("capture/shots.jsonl", reconstruct_main, ["cameras"], "shots.jsonl"),
    ("capture/calib/intrinsics.json", reconstruct_main, ["cameras"], "intrinsics.json"),
    ("reconstruct/registration.json", reconstruct_main, ["merge", "--force"], "registration"),
    ("reconstruct/merged.ply", reconstruct_main, ["basemesh", "--force"], "merged.ply"),
    ("ground_truth/mesh.ply", estimate_main, [*ESTIMATE_ARGS, "--force"], "mesh.ply"),
    ("ground_truth/cameras.json", estimate_main, [*ESTIMATE_ARGS, "--force"], "cameras.json"),
    ("capture/images/0003.png", estimate_main, [*ESTIMATE_ARGS, "--force"], "0003.png"),
    ("capture/images/0003.png", reconstruct_main, ["cameras"], "0003.png"),
    (f"{RUN}/slf.npz", render_main, [], "slf.npz"),
    (f"{RUN}/report.json", render_main, [], "report.json"),
    (f"{RUN}/photograph.slf", view_main, ["--export", "{tmp}/export"], "photograph.slf"),
]


def _ids(case) -> str:
    rel, main, args, _ = case
    stage = next((a for a in args if a in ("merge", "register", "cameras", "basemesh")), "")
    prog = {capture_main: "capture", reconstruct_main: "reconstruct", estimate_main: "estimate",
            render_main: "render", view_main: "view"}[main]  # fmt: skip
    return f"{rel.split('/')[-1]}-{prog}{'-' + stage if stage else ''}"


@pytest.mark.parametrize("case", CASES, ids=[_ids(c) for c in CASES])
def test_a_file_cut_short_is_one_message_naming_it(broken, case, capsys, tmp_path):
    rel, main, args, expected = case
    rig_copy = tmp_path / "rig.toml"
    rig_copy.write_bytes((broken / "rig.toml").read_bytes())
    path = broken / rel
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    state = snapshot(broken), manifest(broken) if rel != "session.json" else None
    argv = [a.format(root=broken, rig=rig_copy, tmp=tmp_path) for a in args]
    capsys.readouterr()
    code = main([str(broken), *argv])
    captured = capsys.readouterr()
    err = captured.err
    assert code == 1, (code, err)
    assert "Traceback" not in err + captured.out
    errors = [line for line in err.splitlines() if ": error: " in line or " paused " in line]
    assert len(errors) == 1, err
    assert (expected or rel.split("/")[-1]) in errors[0], err
    noise = [line for line in err.splitlines() if line.startswith(("libpng", "[", "Premature"))]
    assert not noise, noise
    if state[1] is not None:
        assert_nothing_lost(broken, *state, damaged=(rel,))


def test_a_cut_short_plan_stops_the_resume_of_a_partial_capture(tmp_path, capsys):
    from capture import CaptureConfig, run_capture
    from rigs import load_rig
    from tests.conftest import SMALL, write_rig

    rig = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="6")
    taken = []

    def stop_after_two() -> bool:
        taken.append(1)
        return len(taken) > 2

    with pytest.raises(KeyboardInterrupt):
        run_capture(tmp_path / "s", load_rig(rig), CaptureConfig(should_stop=stop_after_two))
    plan = tmp_path / "s" / "capture/plan.json"
    plan.write_bytes(plan.read_bytes()[:50])
    state = snapshot(tmp_path / "s"), manifest(tmp_path / "s")
    code = capture_main([str(tmp_path / "s"), "--rig", str(rig), "--resume"])
    err = capsys.readouterr().err
    assert code == 1 and "plan.json: cannot read as JSON" in err and "--force" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert_nothing_lost(tmp_path / "s", *state, damaged=("capture/plan.json",))
