"""Tests for capture._atomic and capture._session."""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import pytest

from capture import (
    SESSION_SCHEMA,
    Session,
    SessionError,
    StageOutput,
    _atomic,
    _session,
    append_jsonl,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    code_version,
    read_jsonl,
    run_stage,
    sha256_bytes,
    sha256_file,
    sha256_json,
    stage_status,
    write_new_bytes,
)


def _temps(directory: Path) -> list[Path]:
    return sorted(p for p in directory.rglob("*") if p.name.startswith(_atomic.TMP_PREFIX))


# ---------------------------------------------------------------------------------------------
# _atomic
# ---------------------------------------------------------------------------------------------


def test_atomic_write_replaces_content_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "file.bin"
    atomic_write_bytes(target, b"old")
    atomic_write_bytes(target, b"new content")
    assert target.read_bytes() == b"new content"
    assert _temps(tmp_path) == []


def test_atomic_write_text_and_json_format(tmp_path: Path) -> None:
    atomic_write_text(tmp_path / "t.txt", "héllo\n")
    assert (tmp_path / "t.txt").read_bytes() == "héllo\n".encode()
    atomic_write_json(tmp_path / "j.json", {"b": 1, "a": [1, 2]})
    text = (tmp_path / "j.json").read_text()
    assert text == json.dumps({"b": 1, "a": [1, 2]}, indent=2) + "\n"


def test_atomic_write_json_rejects_nan_and_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "j.json"
    atomic_write_json(target, {"x": 1})
    with pytest.raises(ValueError):
        atomic_write_json(target, {"x": float("nan")})
    assert json.loads(target.read_text()) == {"x": 1}
    assert _temps(tmp_path) == []


def test_crash_during_replace_keeps_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"precious")

    def crash(src: object, dst: object) -> None:
        raise OSError("simulated crash")

    monkeypatch.setattr(_atomic.os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        atomic_write_bytes(target, b"half-written garbage")
    assert target.read_bytes() == b"precious"
    assert _temps(tmp_path) == []


def test_interrupt_during_write_removes_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(_atomic.os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(tmp_path / "x.bin", b"data")
    assert not (tmp_path / "x.bin").exists()
    assert _temps(tmp_path) == []


def test_write_new_bytes_creates_then_refuses_existing(tmp_path: Path) -> None:
    target = tmp_path / "capture" / "shot_0001.raw"
    write_new_bytes(target, b"first")
    assert target.read_bytes() == b"first"
    with pytest.raises(FileExistsError) as info:
        write_new_bytes(target, b"second")
    assert str(target) in str(info.value)
    assert "refusing to overwrite" in str(info.value)
    assert target.read_bytes() == b"first"
    assert _temps(tmp_path) == []


def test_write_new_bytes_race_is_caught_by_link(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Another writer creates the target between the existence check and the link.
    target = tmp_path / "shot.raw"
    real_link = os.link

    def racing_link(src: str, dst: str) -> None:
        Path(dst).write_bytes(b"the other writer")
        real_link(src, dst)

    monkeypatch.setattr(_atomic.os, "link", racing_link)
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_new_bytes(target, b"mine")
    assert target.read_bytes() == b"the other writer"
    assert _temps(tmp_path) == []


def test_jsonl_roundtrip(tmp_path: Path) -> None:
    path = tmp_path / "log" / "shots.jsonl"
    append_jsonl(path, {"i": 0, "name": "a"})
    append_jsonl(path, {"i": 1, "name": "b\nc"})
    assert path.read_text().count("\n") == 2
    records, ignored = read_jsonl(path)
    assert records == [{"i": 0, "name": "a"}, {"i": 1, "name": "b\nc"}]
    assert ignored == 0


def test_append_jsonl_rejects_non_mapping_and_nan(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    with pytest.raises(TypeError):
        append_jsonl(path, [1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        append_jsonl(path, {"x": float("inf")})
    assert not path.exists()


def test_read_jsonl_ignores_torn_last_line(tmp_path: Path) -> None:
    path = tmp_path / "shots.jsonl"
    path.write_bytes(b'{"i":0}\n{"i":1}\n{"i":2,"na')
    records, ignored = read_jsonl(path)
    assert records == [{"i": 0}, {"i": 1}]
    assert ignored == 1


def test_read_jsonl_rejects_bad_middle_line(tmp_path: Path) -> None:
    path = tmp_path / "shots.jsonl"
    path.write_bytes(b'{"i":0}\n{"i":1,,}\n{"i":2}\n')
    with pytest.raises(ValueError) as info:
        read_jsonl(path)
    message = str(info.value)
    assert str(path) in message
    assert "line 2" in message


def test_read_jsonl_rejects_non_object_middle_line(tmp_path: Path) -> None:
    path = tmp_path / "shots.jsonl"
    path.write_bytes(b'{"i":0}\n[1,2]\n{"i":2}\n')
    with pytest.raises(ValueError, match=r"line 2: expected a JSON object, found list"):
        read_jsonl(path)


def test_append_after_torn_line_repairs_file(tmp_path: Path) -> None:
    path = tmp_path / "shots.jsonl"
    path.write_bytes(b'{"i":0}\n{"i":1,"tor')
    append_jsonl(path, {"i": 1})
    assert read_jsonl(path) == ([{"i": 0}, {"i": 1}], 0)


def test_append_after_complete_line_without_newline_keeps_it(tmp_path: Path) -> None:
    path = tmp_path / "shots.jsonl"
    path.write_bytes(b'{"i":0}\n{"i":1}')  # e.g. hand-edited, newline missing
    append_jsonl(path, {"i": 2})
    assert read_jsonl(path) == ([{"i": 0}, {"i": 1}, {"i": 2}], 0)


def test_sha256_helpers(tmp_path: Path) -> None:
    data = os.urandom(3 * (1 << 20) + 123)  # spans several streaming blocks
    path = tmp_path / "big.bin"
    path.write_bytes(data)
    expected = "sha256:" + hashlib.sha256(data).hexdigest()
    assert sha256_file(path) == expected
    assert sha256_bytes(data) == expected
    assert sha256_json({"a": 1, "b": [1, 2]}) == sha256_json({"b": (1, 2), "a": 1})
    assert sha256_json({"a": 1}) == sha256_bytes(b'{"a":1}')
    assert sha256_json({"a": 1}) != sha256_json({"a": 2})


# ---------------------------------------------------------------------------------------------
# Session manifest
# ---------------------------------------------------------------------------------------------


def test_create_writes_initial_manifest(tmp_path: Path) -> None:
    root = tmp_path / "sess"
    session = Session.open(root, create=True)
    assert session.root == root.resolve()
    manifest = json.loads((root / "session.json").read_text())
    assert manifest["schema"] == SESSION_SCHEMA == 1
    assert isinstance(manifest["package_version"], str) and manifest["package_version"]
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z", manifest["created_utc"])
    assert manifest["rig"] is None
    assert manifest["stages"] == {}
    assert manifest["history"] == []
    assert session.manifest() == manifest


def test_open_existing_and_create_again_keeps_manifest(tmp_path: Path) -> None:
    root = tmp_path / "sess"
    Session.open(root, create=True).set_rig("turntable", "sha256:abc")
    before = (root / "session.json").read_bytes()
    assert Session.open(root).manifest()["rig"] == {"name": "turntable", "sha256": "sha256:abc"}
    Session.open(root, create=True)
    assert (root / "session.json").read_bytes() == before


def test_create_refuses_non_empty_folder_without_manifest(tmp_path: Path) -> None:
    (tmp_path / "holiday.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(SessionError, match="non-empty folder"):
        Session.open(tmp_path, create=True)
    assert not (tmp_path / "session.json").exists()


def test_open_missing_folder_or_manifest(tmp_path: Path) -> None:
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path / "nope")
    assert str(tmp_path / "nope") in str(info.value)
    assert "run slf-capture first" in str(info.value)
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path)
    assert str(tmp_path / "session.json") in str(info.value)
    assert "run slf-capture first" in str(info.value)


def _write_manifest(root: Path, **changes: object) -> Path:
    Session.open(root, create=True)
    path = root / "session.json"
    doc = json.loads(path.read_text())
    for key, value in changes.items():
        if value is KeyError:
            del doc[key]
        else:
            doc[key] = value
    path.write_text(json.dumps(doc))
    return path


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    path = _write_manifest(tmp_path / "s", schema=3)
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path / "s")
    message = str(info.value)
    assert message.startswith(str(path))
    assert "field 'schema'" in message
    assert "expected 1" in message
    assert "found 3" in message
    assert "newer version" in message


def test_schema_of_wrong_type_is_refused(tmp_path: Path) -> None:
    _write_manifest(tmp_path / "s", schema=True)
    with pytest.raises(SessionError, match=r"field 'schema': expected 1, found a boolean true"):
        Session.open(tmp_path / "s")


def test_missing_field_is_refused(tmp_path: Path) -> None:
    path = _write_manifest(tmp_path / "s", stages=KeyError)
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path / "s")
    message = str(info.value)
    assert str(path) in message
    assert "field 'stages'" in message
    assert "expected an object" in message
    assert "found nothing (field missing)" in message


def test_mistyped_field_is_refused(tmp_path: Path) -> None:
    path = _write_manifest(tmp_path / "s", history={"not": "a list"})
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path / "s")
    assert str(path) in str(info.value)
    assert "field 'history': expected an array, found an object" in str(info.value)


def test_invalid_json_is_refused(tmp_path: Path) -> None:
    path = _write_manifest(tmp_path / "s")
    path.write_text('{"schema": 1,')
    with pytest.raises(SessionError) as info:
        Session.open(tmp_path / "s")
    message = str(info.value)
    assert str(path) in message
    assert "expected a JSON manifest" in message
    assert "found invalid JSON" in message
    assert "line 1" in message


def test_path_and_rel(tmp_path: Path) -> None:
    session = Session.open(tmp_path / "s", create=True)
    assert session.path("capture/shots.jsonl") == session.root / "capture" / "shots.jsonl"
    assert session.path("a/../b.txt") == session.root / "b.txt"
    for bad in ("../x", "a/../../x", "..", "/etc/passwd"):
        with pytest.raises(SessionError):
            session.path(bad)
    assert session.rel(session.root / "capture" / "x.bin") == "capture/x.bin"
    assert session.rel("capture/./x.bin") == "capture/x.bin"
    with pytest.raises(SessionError, match="outside"):
        session.rel(tmp_path / "elsewhere.txt")
    with pytest.raises(SessionError):
        session.rel(session.root / ".." / "elsewhere.txt")


def test_rel_through_symlinked_root(tmp_path: Path) -> None:
    real = tmp_path / "real"
    session = Session.open(real, create=True)
    (tmp_path / "link").symlink_to(real)
    assert session.rel(tmp_path / "link" / "capture" / "x.bin") == "capture/x.bin"


# ---------------------------------------------------------------------------------------------
# Locking
# ---------------------------------------------------------------------------------------------


def test_lock_held_by_another_session_object(tmp_path: Path) -> None:
    first = Session.open(tmp_path / "s", create=True)
    second = Session.open(tmp_path / "s")  # its own open file description for .lock
    with first.lock():
        assert (first.root / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(SessionError) as info:
            with second.lock():
                pass
        assert "in use" in str(info.value)
        assert f"pid {os.getpid()}" in str(info.value)
        with pytest.raises(SessionError, match="in use"):
            second.set_rig("r", "sha256:0")
        with first.lock():  # re-entrant for the holder
            first.set_rig("r", "sha256:1")
    with second.lock():  # released on exit
        pass
    assert second.manifest()["rig"] == {"name": "r", "sha256": "sha256:1"}


def test_run_stage_refuses_when_locked(tmp_path: Path) -> None:
    first = Session.open(tmp_path / "s", create=True)
    second = Session.open(tmp_path / "s")
    calls: list[int] = []
    with first.lock(), pytest.raises(SessionError, match="in use"):
        run_stage(second, "x", {}, [], lambda: calls.append(1) or StageOutput([]))
    assert calls == []


def test_a_refusal_names_the_stage_that_holds_the_session(tmp_path: Path) -> None:
    # slf-render started while slf-estimate runs is refused; the message says what runs.
    first = Session.open(tmp_path / "s", create=True)
    second = Session.open(tmp_path / "s")
    refusals: list[str] = []

    def body() -> StageOutput:
        with pytest.raises(SessionError) as info, second.lock("stage render"):
            pass
        refusals.append(str(info.value))
        return StageOutput([])

    run_stage(first, "estimate", {}, [], body)
    (message,) = refusals
    assert f"pid {os.getpid()}, running its estimate stage since 20" in message, message
    assert "run this again when it has finished" in message
    with second.lock("stage render"):  # released with the stage
        assert (second.root / ".lock").read_text().split("\n")[1] == "stage render"


# ---------------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------------


class Stage:
    """A toy stage: copies its input, upper-cased, to reconstruct/out.txt."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.calls = 0

    def __call__(self) -> StageOutput:
        self.calls += 1
        data = self.session.path("capture/in.txt").read_bytes()
        out = self.session.path("reconstruct/out.txt")
        atomic_write_bytes(out, data.upper())
        return StageOutput(outputs=[out], summary={"bytes": len(data)})

    def run(self, config: dict | None = None, **kwargs: object) -> _session.StageResult:
        config = {"num_shots": 100, "mode": "fast"} if config is None else config
        return run_stage(self.session, "reconstruct", config, ["capture/in.txt"], self, **kwargs)


@pytest.fixture
def stage(tmp_path: Path) -> Stage:
    session = Session.open(tmp_path / "sess", create=True)
    atomic_write_bytes(session.path("capture/in.txt"), b"hello")
    return Stage(session)


def test_first_run_records_everything(stage: Stage) -> None:
    result = stage.run(code_version="v1")
    assert result.status == "ran"
    assert result.reason == "first run"
    assert result.name == "reconstruct"
    assert result.outputs == ("reconstruct/out.txt",)
    assert result.summary == {"bytes": 5}
    assert result.seconds >= 0
    assert stage.calls == 1
    record = stage.session.stage_record("reconstruct")
    assert record is not None
    assert record["status"] == "ok"
    assert record["config"] == {"num_shots": 100, "mode": "fast"}
    assert record["config_sha256"] == sha256_json({"mode": "fast", "num_shots": 100})
    assert record["code_version"] == "v1"
    assert record["inputs"] == {"capture/in.txt": sha256_bytes(b"hello")}
    assert record["outputs"] == {"reconstruct/out.txt": sha256_bytes(b"HELLO")}
    assert record["summary"] == {"bytes": 5}
    assert record["reason"] == "first run"
    assert record["started_utc"].endswith("Z") and record["finished_utc"].endswith("Z")
    assert stage.session.manifest()["history"] == [record]


def test_rerun_is_skipped_without_calling_body(stage: Stage) -> None:
    stage.run(code_version="v1")
    result = stage.run(code_version="v1")
    assert result.status == "skipped"
    assert result.reason == "up to date (config, inputs and code unchanged)"
    assert result.outputs == ("reconstruct/out.txt",)
    assert result.summary == {"bytes": 5}
    assert stage.calls == 1
    assert len(stage.session.manifest()["history"]) == 1
    assert stage_status(
        stage.session,
        "reconstruct",
        {"mode": "fast", "num_shots": 100},
        ["capture/in.txt"],
        code_version="v1",
    ) == (True, "up to date (config, inputs and code unchanged)")


def test_config_change_reruns_and_names_key(stage: Stage) -> None:
    stage.run()
    result = stage.run({"num_shots": 120, "mode": "fast"})
    assert result.status == "ran"
    assert result.reason == "config changed: num_shots 100 -> 120"
    assert stage.calls == 2
    result = stage.run({"num_shots": 120, "mode": "x" * 100, "extra": True})
    assert result.reason.startswith('config changed: extra (unset) -> true; mode "fast" -> ')
    assert "..." in result.reason  # the long value is cut
    assert len(result.reason) < 120


def test_input_change_reruns_and_names_input(stage: Stage) -> None:
    stage.run()
    atomic_write_bytes(stage.session.path("capture/in.txt"), b"hello!")
    result = stage.run()
    assert result.status == "ran"
    assert result.reason == "input changed: capture/in.txt"
    assert stage.session.path("reconstruct/out.txt").read_bytes() == b"HELLO!"


def test_input_set_change_reruns(stage: Stage) -> None:
    stage.run()
    atomic_write_bytes(stage.session.path("capture/more.txt"), b"more")
    result = run_stage(
        stage.session,
        "reconstruct",
        {"num_shots": 100, "mode": "fast"},
        ["capture/in.txt", stage.session.path("capture/more.txt")],
        stage,
    )
    assert result.status == "ran"
    assert result.reason == "inputs changed: added capture/more.txt"
    record = stage.session.stage_record("reconstruct")
    assert record is not None
    assert list(record["inputs"]) == ["capture/in.txt", "capture/more.txt"]


def test_deleted_output_reruns(stage: Stage) -> None:
    stage.run()
    stage.session.path("reconstruct/out.txt").unlink()
    result = stage.run()
    assert result.status == "ran"
    assert result.reason == "output missing: reconstruct/out.txt"
    assert stage.session.path("reconstruct/out.txt").exists()


def test_modified_output_reruns(stage: Stage, caplog) -> None:
    stage.run()
    stage.session.path("reconstruct/out.txt").write_bytes(b"tampered")
    with caplog.at_level("WARNING", logger="slf"):
        result = stage.run()
    assert result.status == "ran"
    assert result.reason == "output modified: reconstruct/out.txt"
    # The user is told before the file is replaced (the commands print warnings).
    assert "modified: reconstruct/out.txt since the stage wrote it" in caplog.text
    assert stage.session.path("reconstruct/out.txt").read_bytes() == b"HELLO"


def test_code_change_reruns(stage: Stage) -> None:
    stage.run(code_version="v1")
    result = stage.run(code_version="v2")
    assert result.status == "ran"
    assert result.reason == "code changed: v1 -> v2"
    assert stage.calls == 2


def test_code_version_none_ignores_code_changes(stage: Stage) -> None:
    stage.run(code_version="v1")
    result = stage.run(code_version=None)
    assert result.status == "skipped"
    assert result.reason == "up to date (config and inputs unchanged)"
    stage.run(force=True)  # record now has code_version null
    assert stage.session.stage_record("reconstruct")["code_version"] is None
    assert stage.run().status == "skipped"
    assert stage.calls == 2


def test_force_reruns(stage: Stage) -> None:
    stage.run()
    result = stage.run(force=True)
    assert result.status == "ran"
    assert result.reason == "forced (--force)"
    assert stage.calls == 2
    assert len(stage.session.manifest()["history"]) == 2


def test_failing_body_is_recorded_and_next_run_reruns(stage: Stage) -> None:
    stage.run()

    def broken() -> StageOutput:
        raise RuntimeError("solver diverged")

    with pytest.raises(RuntimeError, match="solver diverged"):
        run_stage(
            stage.session,
            "reconstruct",
            {"num_shots": 100, "mode": "fast"},
            ["capture/in.txt"],
            broken,
            force=True,  # it is up to date, so only force would call the body
        )
    record = stage.session.stage_record("reconstruct")
    assert record is not None
    assert record["status"] == "failed"
    assert record["error"] == "RuntimeError: solver diverged"
    assert record["outputs"] == {}
    history = stage.session.manifest()["history"]
    assert [r["status"] for r in history] == ["ok", "failed"]
    result = stage.run()
    assert result.status == "ran"
    assert result.reason == "previous run failed (RuntimeError: solver diverged)"
    assert stage.calls == 2


def test_keyboard_interrupt_is_recorded_as_interrupted(stage: Stage) -> None:
    def interrupted() -> StageOutput:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage(stage.session, "reconstruct", {}, ["capture/in.txt"], interrupted)
    record = stage.session.stage_record("reconstruct")
    assert record is not None and record["status"] == "interrupted"
    assert record["error"] == "KeyboardInterrupt: "
    # The lock was released on the way out.
    with Session.open(stage.session.root).lock():
        pass


def test_missing_input_fails_before_running(stage: Stage) -> None:
    with pytest.raises(SessionError) as info:
        run_stage(stage.session, "reconstruct", {}, ["capture/in.txt", "capture/gone.jsonl"], stage)
    assert "capture/gone.jsonl" in str(info.value)
    assert "reconstruct" in str(info.value)
    assert stage.calls == 0
    assert stage.session.stage_record("reconstruct") is None


def test_input_outside_session_and_single_string_rejected(stage: Stage, tmp_path: Path) -> None:
    outside = tmp_path / "outside.txt"
    outside.write_text("x")
    with pytest.raises(SessionError, match="outside"):
        run_stage(stage.session, "reconstruct", {}, [outside], stage)
    with pytest.raises(SessionError, match="single path"):
        run_stage(stage.session, "reconstruct", {}, "capture/in.txt", stage)  # type: ignore[arg-type]
    assert stage.calls == 0


def test_directory_output_is_a_recorded_failure(stage: Stage) -> None:
    def writes_dir() -> StageOutput:
        d = stage.session.path("render/frames")
        d.mkdir(parents=True)
        (d / "0001.png").write_bytes(b"png")
        return StageOutput(outputs=[d])

    with pytest.raises(SessionError, match="found a directory"):
        run_stage(stage.session, "render", {}, [], writes_dir)
    record = stage.session.stage_record("render")
    assert record is not None and record["status"] == "failed"
    assert "found a directory" in record["error"]


def test_missing_output_and_nan_summary_are_recorded_failures(stage: Stage) -> None:
    with pytest.raises(SessionError, match="render/never.png"):
        run_stage(stage.session, "render", {}, [], lambda: StageOutput(["render/never.png"]))
    with pytest.raises(SessionError, match="summary"):
        run_stage(stage.session, "render", {}, [], lambda: StageOutput([], {"rmse": float("nan")}))
    assert stage.session.stage_record("render")["status"] == "failed"


def test_body_may_update_manifest_through_same_session(stage: Stage) -> None:
    def capture() -> StageOutput:
        stage.session.set_rig("turntable", "sha256:feed")
        return StageOutput([])

    run_stage(stage.session, "capture", {}, [], capture)
    manifest = stage.session.manifest()
    assert manifest["rig"] == {"name": "turntable", "sha256": "sha256:feed"}
    assert manifest["stages"]["capture"]["status"] == "ok"


def test_unjsonable_config_rejected(stage: Stage) -> None:
    with pytest.raises(SessionError, match="config"):
        run_stage(stage.session, "reconstruct", {"f": object()}, [], stage)
    assert stage.calls == 0


# ---------------------------------------------------------------------------------------------
# code_version
# ---------------------------------------------------------------------------------------------


def test_code_version_tracks_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "slf_test_pkg_cv"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "mod.py").write_text("X = 1\n")
    (pkg / "notes.txt").write_text("not code")
    monkeypatch.syspath_prepend(str(tmp_path))
    code_version.cache_clear()

    first = code_version("slf_test_pkg_cv")
    assert re.fullmatch(re.escape(_session.package_version()) + r"\+[0-9a-f]{12}", first)

    (pkg / "notes.txt").write_text("changed, but not code")
    code_version.cache_clear()
    assert code_version("slf_test_pkg_cv") == first

    (pkg / "sub" / "mod.py").write_text("X = 2\n")
    assert code_version("slf_test_pkg_cv") == first  # cached for the life of the process
    code_version.cache_clear()
    second = code_version("slf_test_pkg_cv")
    assert second != first
    code_version.cache_clear()


def test_code_version_rejects_non_packages() -> None:
    with pytest.raises(ValueError, match="not found"):
        code_version("slf_no_such_package_anywhere")
    with pytest.raises(ValueError, match="expected a package"):
        code_version("json.decoder")
    with pytest.raises(ValueError):
        code_version()


def test_a_missing_input_is_hinted_by_the_first_missing_link_of_its_chain():
    from capture.layout import CAMERAS, MERGED, REGISTRATION, SCANS, SHOTS, SUBDIV, missing_hint

    def holding(*rels):
        return lambda rel: rel in rels

    # A photos-only session: a mesh is made from the photos (its cameras first); a
    # registration is told to import scans, not to register.
    for rel in (MERGED, SUBDIV):
        assert "whose cameras stage" in missing_hint(holding(SHOTS), rel), rel
        assert "photo-mesh stage" in missing_hint(holding(SHOTS, CAMERAS), rel), rel
    assert "import-scans" in missing_hint(holding(SHOTS), REGISTRATION)
    assert "whose register stage" in missing_hint(holding(SHOTS, SCANS), SUBDIV)
    assert "whose merge stage" in missing_hint(holding(SCANS, REGISTRATION), SUBDIV)
    assert "whose cameras stage" in missing_hint(holding(SHOTS), CAMERAS)
    assert "slf-capture SESSION --rig" in missing_hint(holding(), CAMERAS)
