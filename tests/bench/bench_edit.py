"""Editing against ground truth: ``slf-render SESSION edit --rotate-environment 0,0,30``
against the simulated world photographed with its lights rotated by 30 degrees about
the vertical through the object's centre (the issue's target: 28 dB or more).

Uses the gantry estimates of ``bench_estimate`` (run first when missing). At each
held-out pose of the run's report: the exact radiance of the rotated world (pixel
centres, no noise) against the edited field's render, over the object's interior
pixels, 8-bit sRGB, pooled; beside it the unedited field against the rotated world
(what the edit gains) and against the original world (the field's own accuracy, the
edit's ceiling). Writes ``edit.csv``.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

RUNS = [
    ("pfa q2", "pfa-q2-l0.3-s3-gt", ["--method", "pfa", "--dim", "2"]),
    ("pfa q2 s4", "pfa-q2-l0.3-s4-gt", ["--method", "pfa", "--dim", "2", "--subdivision", "4"]),
]
ANGLES_DEG = (0.0, 0.0, 30.0)


def _pooled(pairs) -> float:
    sq = sum(a for a, _ in pairs)
    n = sum(b for _, b in pairs)
    return round(float(10 * np.log10(255.0**2 / (sq / n))), 2)


def run(out: Path) -> dict:
    from capture import Session
    from estimate import read_slf_npz
    from estimate._stages import GT_CAMERAS, _cameras, _interior, scene_occluders
    from estimate._views import to_srgb8
    from render import SlfScene
    from render._edit import environment_rotation, rotated
    from rigs import load_rig
    from rigs.sim import SimCamera, build_world
    from tests.bench.bench_estimate import _capture, _estimate

    session_path = _capture(out / "work" / "gantry")
    session = Session.open(session_path)
    rig = load_rig(session.path("rig.toml"))
    world, _ = build_world(rig)
    exposure = float(rig.camera.exposure)
    truth_poses = {
        int(s["index"]): np.asarray(s["world_from_cam"], np.float64)
        for s in json.loads(session.path(GT_CAMERAS).read_text())["shots"]
    }
    cameras, _, shots, _ = _cameras(session, GT_CAMERAS)
    turn = environment_rotation(ANGLES_DEG)
    rows = []
    print(f"\nedit --rotate-environment {ANGLES_DEG} against the world with rotated lights")
    print("run | edited vs rotated | unedited vs rotated | unedited vs original")
    for label, name, args in RUNS:
        if not session.path(f"estimate/{name}/slf.npz").is_file():
            _estimate(session_path, args)
        field, geometry = read_slf_npz(session.path(f"estimate/{name}/slf.npz"))
        occluders = scene_occluders(session, "ground-truth", None)
        plain = SlfScene(field, geometry, occluders)
        edited = SlfScene(rotated(field, turn), geometry, occluders)
        centre, _ = plain.centre_and_radius()
        turned = copy.copy(world)  # the same world, its lights rotated about the centre
        turned._light_positions = (world._light_positions - centre) @ turn.T + centre
        report = json.loads(session.path(f"estimate/{name}/report.json").read_text())
        acc = {"edited_vs_rotated_db": [], "unedited_vs_rotated_db": [],
               "unedited_vs_original_db": []}  # fmt: skip
        for view in report["views"]:
            intrinsics, pose = cameras[shots.index(view["shot"])]

            def truth(w, intrinsics=intrinsics, shot=view["shot"]):
                r = SimCamera(w, intrinsics, samples_per_pixel=1, noise_sigma=0.0).render_linear(
                    truth_poses[shot], pixel_centres=True
                )
                return to_srgb8(r.radiance * exposure), r.object_coverage > 0.5

            rotated_truth, m1 = truth(turned)
            original_truth, m2 = truth(world)
            a, b = edited.render(intrinsics, pose), plain.render(intrinsics, pose)
            mask = _interior(b.object_mask) & m1 & m2
            for key, frame, target in (
                ("edited_vs_rotated_db", a, rotated_truth),
                ("unedited_vs_rotated_db", b, rotated_truth),
                ("unedited_vs_original_db", b, original_truth),
            ):
                d = to_srgb8(frame.linear)[mask].astype(np.float64) - target[mask]
                acc[key].append((float(np.sum(d**2)) / 3.0, int(mask.sum())))
        row = {"label": label, "run": name, **{k: _pooled(v) for k, v in acc.items()}}
        rows.append(row)
        print(f"{label} | {row['edited_vs_rotated_db']} | {row['unedited_vs_rotated_db']} | "
              f"{row['unedited_vs_original_db']}", flush=True)  # fmt: skip
    keys = list(rows[0])
    (out / "edit.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )
    return {"benchmark": "edit", "rotate_environment_deg": list(ANGLES_DEG), "rows": rows}
