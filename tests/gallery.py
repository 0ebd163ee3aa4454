"""The gallery of simulated objects: what labs photograph, each with its exact truth.

Every entry is a set of ``key = value`` overrides of the shipped ``rigs/sim.toml`` (the
default gantry), so that each object goes through the same rig, photos and scans:

- ``blob``: smooth bumps and a self-occluding dimple (the shipped default);
- ``torus``: a hole through the object (genus one);
- ``bunny``: the Stanford bunny's scanned shape (``../shared/data``, Stanford's zippered
  mesh, y-up, stood up on the platform and scaled to 0.15 m): thin ears, folds under the
  chin, holes in its base where the scanner never saw;
- ``cup``: a deep concavity, its floor seen only from high up;
- ``leaf``: a thin, bent part (3.6 mm thick at 0.12 m), both sides seen;
- ``bumpy``: fine surface detail, the blob with 600 bumps of 1.5 mm.

The materials differ too (glossy glaze, textures a feature matcher can hold on to, or
not), each within what the simulator's renderer models.
"""

from __future__ import annotations

from pathlib import Path

from tests.conftest import SHARED_DATA, write_rig

BUNNY_MESH = SHARED_DATA / "stanford-bunny-scans" / "reconstruction" / "bun_zipper.ply"

GALLERY: dict[str, dict[str, str]] = {
    "blob": {},
    "torus": {"object": '"torus"'},
    "bunny": {
        "object": f'"{BUNNY_MESH}"',
        "object_up": '"+y"',
        "object_size_m": "0.15",
        "albedo": '"marble"',
        "specular": "0.7",
        "roughness": "0.2",
    },
    "cup": {"object": '"cup"', "albedo": '"marble"', "specular": "0.8", "roughness": "0.15"},
    "leaf": {
        "object": '"leaf"',
        "object_triangles": "40000",
        "albedo": '"checker"',
        "specular": "0.4",
        "roughness": "0.35",
    },
    "bumpy": {"object": '"bumpy"', "object_triangles": "200000"},
}


def gallery_rig(folder: Path, name: str, **overrides: str) -> Path:
    """Write the rig file of gallery object ``name`` (with further ``overrides`` of
    ``rigs/sim.toml``'s keys) into ``folder``; returns its path."""
    if name not in GALLERY:
        raise KeyError(f"no gallery object {name!r}: expected one of {', '.join(GALLERY)}")
    return write_rig(folder, "sim.toml", **{**GALLERY[name], **overrides})
