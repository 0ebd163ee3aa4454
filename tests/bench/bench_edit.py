"""Editing against ground truth: ``slf-render SESSION edit --rotate-environment 0,0,30``
against the simulated world photographed with its lights rotated by 30 degrees about
the vertical through the object's centre (the issue's target: 28 dB or more, on a
glossy material with distant lights).

Two worlds: the default gantry (gold paint, lights about 1.5 m away: the estimates of
``bench_estimate``) and the issue's case, ``glossy``: the same rig with a dark glossy
material (albedo 0.1, specular 1.5, roughness 0.2) and the lights 15 times farther
(and 225 times stronger, the same irradiance), so that the lighting is nearly a
function of direction only, which is what rotating the environment assumes; and
``glossy-black``, the same with albedo 0.01, to show how much of the gap is the diffuse
shading (which lives in the median and does not turn). Missing
captures and estimates are run first. At each
held-out pose of the run's report: the exact radiance of the rotated world (pixel
centres, no noise) against the edited field's render, over the object's interior
pixels, 8-bit sRGB, pooled; beside it the unedited field against the rotated world
(what the edit gains) and against the original world (the field's own accuracy).

The edit as ``slf-render edit`` makes it relights the medians (``render._edit.
relit_medians``); the paper's edit keeps them (``--keep-median``); ``--match-normals``
(``render._edit.normal_matched``, for one material) takes each point's view-dependent
part from the point whose normal is nearest R^T n; all three are columns. Two
bounds go beside them, with a perfect field in place of the estimate: the world's own
radiance looked up at the rotated reflected direction (what the paper's edit gives at
best: a GGX lobe is not a function of the reflected direction alone, and the diffuse
shading and the cast shadows do not turn), and the same with the diffuse part exactly
relit (what a perfect median relight could add). Writes ``edit.csv``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np

PFA_S3 = ("pfa-q2-l0.3-s3-gt", ["--method", "pfa", "--dim", "2"])
PFA_S4 = ("pfa-q2-l0.3-s4-gt", ["--method", "pfa", "--dim", "2", "--subdivision", "4"])
RUNS = [  # (label, world, run, arguments)
    ("gold paint, near lights, pfa q2", "gantry", *PFA_S3),
    ("gold paint, near lights, pfa q2 s4", "gantry", *PFA_S4),
    ("glossy, distant lights, pfa q2", "glossy", *PFA_S3),
    ("glossy, distant lights, pfa q2 s4", "glossy", *PFA_S4),
    ("black glossy, distant lights, pfa q2 s4", "glossy-black", *PFA_S4),
    (
        "glossy, distant lights, fq 64 s4",
        "glossy",
        "fq-k64-l1-s4-gt",
        ["--method", "fq", "--codewords", "64", "--subdivision", "4"],
    ),
]
ALBEDO = {"glossy": "[0.10, 0.09, 0.08]", "glossy-black": "[0.01, 0.01, 0.01]"}
GLOSSY_MATERIAL = "[sim.material]\nalbedo = {albedo}\nspecular = 1.5\nroughness = 0.2\n\n"
GLOSSY_LIGHTS = (
    "[[sim.lights]]\nposition_m = [12.0, -7.5, 18.0]\ncolor = [540.0, 517.5, 472.5]\n\n"
    "[[sim.lights]]\nposition_m = [-13.5, 9.0, 9.0]\ncolor = [180.0, 202.5, 247.5]\n\n"
)


def glossy_rig_text(albedo: str = ALBEDO["glossy"]) -> str:
    """``rigs/sim.toml`` with the glossy material (diffuse ``albedo``, a TOML triple) and
    the default lights 15 times farther away (``rigs/sim.toml``'s lights at 1.2-1.6 m,
    here at 18-24 m)."""
    import re

    from tests.conftest import RIGS

    text = (RIGS / "sim.toml").read_text()
    material = GLOSSY_MATERIAL.format(albedo=albedo)
    text, count = re.subn(r"\[sim.material\]\n(?:[^\[\n].*\n)+", material, text)
    first, errors = text.find("\n[[sim.lights]]") + 1, text.find("\n[sim.errors]\n") + 1
    if count != 1 or not 0 < first < errors:
        raise RuntimeError("rigs/sim.toml: cannot find [sim.material] and its [[sim.lights]]")
    return text[:first] + GLOSSY_LIGHTS + text[errors:]


def _session(out: Path, world: str) -> Path:
    from tests.bench.bench_estimate import _capture

    if world == "gantry":
        return _capture(out / "work" / "gantry")
    from capture import CaptureConfig, run_capture
    from rigs import load_rig

    folder = out / "work" / world
    session = folder / "session"
    if not (session / "ground_truth" / "cameras.json").is_file():
        (folder / "rigs").mkdir(parents=True, exist_ok=True)
        rig = folder / "rigs" / f"sim-{world}.toml"
        rig.write_text(glossy_rig_text(ALBEDO[world]))
        print(f"capturing {session} ...", flush=True)
        run_capture(session, load_rig(rig), CaptureConfig(scans=False))
    return session


ANGLES_DEG = (0.0, 0.0, 30.0)


def _pooled(pairs) -> float:
    sq = sum(a for a, _ in pairs)
    n = sum(b for _, b in pairs)
    return round(float(10 * np.log10(255.0**2 / (sq / n))), 2)


def _perfect_field(world, turned, intrinsics, pose, mask, gain, turn):
    """sRGB (k, 3) at the ``mask`` pixels of a perfect field under the edit: the paper's
    (the original world's radiance towards v', the view whose reflection is R^T w~) and
    with the diffuse part exactly relit (``turned`` is the world with rotated lights)."""
    from estimate import to_srgb8
    from rigs.sim._camera import _cached_rays

    rays = _cached_rays(intrinsics, 1, None).reshape(-1, 3) @ pose[:3, :3].T
    sel = mask.reshape(-1)
    rays = rays[sel]
    hits = world.cast_rays(np.broadcast_to(pose[:3, 3], rays.shape), rays)
    g, p, x = hits.geometry_ids, hits.primitive_ids, hits.points
    n = world.normals(g, p, x)
    v = -rays
    w = 2 * np.einsum("ij,ij->i", n, v)[:, None] * n - v
    w = w @ turn  # rows R^T w
    v2 = 2 * np.einsum("ij,ij->i", n, w)[:, None] * n - w
    paper = world.shade(g, p, x, v2)

    def diffuse(wd):
        out = copy.copy(wd)
        out.material = dataclasses.replace(wd.material, specular=0.0)
        return out.shade(g, p, x, v)

    relit = paper - diffuse(world) + diffuse(turned)
    return to_srgb8(paper * gain), to_srgb8(relit * gain)


def run(out: Path) -> dict:
    from capture import Session
    from estimate import read_slf_npz, to_srgb8
    from estimate._stages import GT_CAMERAS, interior_mask, scene_occluders
    from reconstruct import read_cameras
    from render import SlfScene
    from render._edit import environment_rotation, normal_matched, relit_medians, rotated
    from rigs import load_rig
    from rigs.sim import SimCamera, build_world
    from tests.bench.bench_estimate import _estimate

    turn = environment_rotation(ANGLES_DEG)
    rows = []
    print(f"\nedit --rotate-environment {ANGLES_DEG} against the world with rotated lights")
    print("run | edited | paper's edit | --match-normals | unedited vs rotated | "
          "unedited vs original | "
          "perfect field, paper's edit | perfect field, relit")  # fmt: skip
    for label, world_name, name, args in RUNS:
        session_path = _session(out, world_name)
        session = Session.open(session_path)
        rig = load_rig(session.path("rig.toml"))
        world, _ = build_world(rig)
        exposure = float(rig.camera.exposure)
        truth_poses = {
            int(s["index"]): np.asarray(s["world_from_cam"], np.float64)
            for s in json.loads(session.path(GT_CAMERAS).read_text())["shots"]
        }
        cameras, _, shots, _ = read_cameras(session, GT_CAMERAS)
        if not session.path(f"estimate/{name}/slf.npz").is_file():
            _estimate(session_path, args)
        field, geometry = read_slf_npz(session.path(f"estimate/{name}/slf.npz"))
        occluders = scene_occluders(session, "ground-truth", None)
        plain = SlfScene(field, geometry, occluders)
        paper_edit = SlfScene(rotated(field, turn), geometry, occluders)
        relit = relit_medians(rotated(field, turn), turn)[0]
        edited = SlfScene(relit, geometry, occluders)
        matched = SlfScene(normal_matched(relit, turn)[0], geometry, occluders)
        centre, _ = plain.centre_and_radius()
        turned = copy.copy(world)  # the same world, its lights rotated about the centre
        turned._light_positions = (world._light_positions - centre) @ turn.T + centre
        report = json.loads(session.path(f"estimate/{name}/report.json").read_text())
        acc = {"edited_vs_rotated_db": [], "paper_edit_vs_rotated_db": [],
               "matched_normals_vs_rotated_db": [],
               "unedited_vs_rotated_db": [], "unedited_vs_original_db": [],
               "perfect_field_paper_edit_db": [], "perfect_field_relit_db": []}  # fmt: skip
        for view in report["views"]:
            intrinsics, pose = cameras[shots.index(view["shot"])]

            def truth(w, intrinsics=intrinsics, pose=truth_poses[view["shot"]], gain=exposure):
                r = SimCamera(w, intrinsics, samples_per_pixel=1, noise_sigma=0.0).render_linear(
                    pose, pixel_centres=True
                )
                return to_srgb8(r.radiance * gain), r.object_coverage > 0.5

            rotated_truth, m1 = truth(turned)
            original_truth, m2 = truth(world)
            a, b = edited.render(intrinsics, pose), plain.render(intrinsics, pose)
            c = paper_edit.render(intrinsics, pose)
            m = matched.render(intrinsics, pose)
            mask = interior_mask(b.object_mask) & m1 & m2
            bounds = _perfect_field(world, turned, intrinsics, truth_poses[view["shot"]],
                                    mask, exposure, turn)  # fmt: skip
            for key, values, target in (
                ("edited_vs_rotated_db", to_srgb8(a.linear)[mask], rotated_truth),
                ("paper_edit_vs_rotated_db", to_srgb8(c.linear)[mask], rotated_truth),
                ("matched_normals_vs_rotated_db", to_srgb8(m.linear)[mask], rotated_truth),
                ("unedited_vs_rotated_db", to_srgb8(b.linear)[mask], rotated_truth),
                ("unedited_vs_original_db", to_srgb8(b.linear)[mask], original_truth),
                ("perfect_field_paper_edit_db", bounds[0], rotated_truth),
                ("perfect_field_relit_db", bounds[1], rotated_truth),
            ):
                d = values.astype(np.float64) - target[mask]
                acc[key].append((float(np.sum(d**2)) / 3.0, int(mask.sum())))
        row = {"label": label, "world": world_name, "run": name,
               **{k: _pooled(v) for k, v in acc.items()}}  # fmt: skip
        rows.append(row)
        print(label, "|", " | ".join(str(v) for v in list(row.values())[3:]), flush=True)
    keys = list(rows[0])
    (out / "edit.csv").write_text(
        "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
    )
    return {"benchmark": "edit", "rotate_environment_deg": list(ANGLES_DEG), "rows": rows}
