"""The command family (capture.command): every slf-* command has --version and shows its
defaults, takes flags before or after a stage, and maps errors to exit codes."""

from __future__ import annotations

import pytest

from capture import command
from capture._cli import main as capture_main
from estimate._cli import main as estimate_main
from reconstruct import ReconstructError
from reconstruct._cli import main as reconstruct_main
from render._cli import main as render_main
from render._viewer import main as view_main

MAINS = {
    "slf-capture": capture_main,
    "slf-reconstruct": reconstruct_main,
    "slf-estimate": estimate_main,
    "slf-render": render_main,
    "slf-view": view_main,
}


@pytest.mark.parametrize("prog", sorted(MAINS))
def test_every_command_reports_its_version(prog, capsys):
    with pytest.raises(SystemExit) as exit_:
        MAINS[prog](["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"{prog} {command.version()}"


@pytest.mark.parametrize("prog", sorted(MAINS))
def test_every_flag_with_a_default_says_it_in_the_help(prog, capsys):
    # A flag with a value default: the value is in its help line (slf-capture's value
    # defaults are its subcommands', shown with the same formatter).
    argv = ["session", "import-photos", "--help"] if prog == "slf-capture" else ["--help"]
    with pytest.raises(SystemExit):
        MAINS[prog](argv)
    text = " ".join(capsys.readouterr().out.split())
    assert "--version" in text or prog == "slf-capture"
    shown = {"slf-reconstruct": "(default: 4000)", "slf-estimate": "(default: 8)",
             "slf-render": "(default: 20.0)", "slf-view": "(default: 8000)",
             "slf-capture": "(default: auto)"}  # fmt: skip
    assert shown[prog] in text


def test_render_help_names_the_edit_stage_and_its_flags(capsys):
    with pytest.raises(SystemExit):
        render_main(["--help"])
    text = capsys.readouterr().out
    assert "{render,edit,report}" in text and "edit stage:" in text
    assert "--rotate-environment-deg AX,AY,AZ" in text


def test_flags_may_come_before_the_stage(tmp_path, capsys):
    # Before, "SESSION --force cameras" was refused as a usage error; now both orders
    # reach the session (missing here, so the stage's own error, exit 1).
    missing = str(tmp_path / "none")
    for argv in ([missing, "--force", "cameras"], [missing, "cameras", "--force"]):
        assert reconstruct_main(argv) == 1
        assert "session folder not found" in capsys.readouterr().err


def test_run_maps_errors_to_exit_codes(capsys):
    def fails():
        raise ReconstructError("reconstruct/cameras.json: schema: expected 1, found 2")

    assert command.run("slf-x", fails) == command.EXIT_ERROR
    assert capsys.readouterr().err == (
        "slf-x: error: reconstruct/cameras.json: schema: expected 1, found 2\n"
    )

    def interrupted():
        raise KeyboardInterrupt

    assert command.run("slf-x", interrupted) == command.EXIT_INTERRUPTED
    assert capsys.readouterr().err == "slf-x: interrupted\n"
    assert command.run("slf-x", lambda: None) == command.EXIT_OK

    def bug():
        raise ZeroDivisionError  # not an SlfError: a bug keeps its traceback

    with pytest.raises(ZeroDivisionError):
        command.run("slf-x", bug)


def test_usage_errors_name_the_flag(capsys):
    assert estimate_main(["session", "--spacing-px", "0"]) == command.EXIT_USAGE
    expected = "slf-estimate: --spacing-px: expected a number > 0 (pixels), found 0.0\n"
    assert capsys.readouterr().err == expected


def test_every_package_error_is_an_slf_error():
    from capture import CaptureError
    from estimate import EstimateError
    from render import RenderError
    from rigs import RigError, SlfError

    for error in (RigError, CaptureError, ReconstructError, EstimateError, RenderError):
        assert issubclass(error, SlfError)
    # Each package's own: a render error is not an estimate error.
    assert not issubclass(RenderError, EstimateError)
