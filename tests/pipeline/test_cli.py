"""The command line's conventions: logging options before or after the command, one name per concept, help
for every option, exit codes in --help, `config --explain`."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from pipeline.cli import _console_level, _parser, main
from pipeline.core import errors
from pipeline.core.config import Config, DepthStageConfig, explain, field_docs, load_config

ROOT = Path(__file__).resolve().parents[2]


def koopgait(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, cwd=ROOT)


def _parsers(parser: argparse.ArgumentParser, name: str = "koopgait"):
    """Every (name, parser) of the command line, subcommands' subcommands included."""
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {command}")


def test_every_argument_and_option_has_help():
    missing = [f"{name}: {'/'.join(a.option_strings) or a.dest}" for name, parser in _parsers(_parser())
               for a in parser._actions if not a.help or a.help == argparse.SUPPRESS]
    assert not missing, missing
    commands = [name for name, _ in _parsers(_parser())]
    assert {"koopgait run", "koopgait models evaluate", "koopgait config"} <= set(commands)


def test_one_name_per_concept():
    """--workers (never --processes), --figure (never --plot); evaluate's positional names what it is."""
    options = {name: {s for a in p._actions for s in a.option_strings} for name, p in _parsers(_parser())}
    assert all("--processes" not in o and "--plot" not in o for o in options.values())
    for command in ("run", "compare", "batch", "bench"):
        assert "--workers" in options[f"koopgait {command}"], command
    for command in ("inspect", "calibrate-depth"):
        assert "--figure" in options[f"koopgait {command}"], command
    evaluate = dict(_parsers(_parser()))["koopgait evaluate"]
    assert [a.metavar for a in evaluate._actions if not a.option_strings] == ["RUN_OUT"]
    assert "RUN_OUT" in evaluate.format_usage()


@pytest.mark.parametrize("old", [["run", "rec", "--out", "o", "--processes", "2"],
                                 ["calibrate-depth", "walls", "--out", "n.yaml", "--plot", "p.png"]])
def test_old_spellings_are_usage_errors(old, capsys):
    with pytest.raises(SystemExit) as exit_:
        _parser().parse_args(old)
    assert exit_.value.code == 2
    assert f"unrecognized arguments: {old[-2]} {old[-1]}" in capsys.readouterr().err


def test_workers_must_be_positive(tmp_path, capsys):
    assert main(["run", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert capsys.readouterr().err == "koopgait: error: --workers: must be at least 1, found 0\n"


@pytest.mark.parametrize("argv, level", [
    ([], logging.WARNING),
    (["-v"], logging.INFO),
    (["-vv"], logging.DEBUG),
    (["-v", "@", "-v"], logging.DEBUG),  # one -v before the command, one after: they add up
    (["@", "--verbose"], logging.INFO),
    (["-q"], logging.ERROR),
    (["@", "--quiet"], logging.ERROR),
    (["--log-level", "error", "-v"], logging.ERROR),
    (["@", "--log-level", "INFO"], logging.INFO),
    (["--debug"], logging.DEBUG),
    (["@", "--debug", "-q"], logging.DEBUG),
])
def test_console_level(argv, level):
    parser = _parser()
    at = argv.index("@") if "@" in argv else len(argv)
    args = parser.parse_args([*argv[:at], "config", *argv[at + 1:]])
    assert _console_level(parser, args) == level


@pytest.mark.parametrize("argv, debug", [(["--debug", "config"], True), (["config", "--debug"], True),
                                         (["config"], False), (["-q", "config"], False)])
def test_a_subcommand_does_not_clobber_the_top_level_value(argv, debug):
    args = _parser().parse_args(argv)
    assert args.debug is debug and args.quiet is (argv[0] == "-q")
    assert args.verbose == 0 and args.log_level is None


def test_quiet_and_verbose_contradict(capsys):
    parser = _parser()
    with pytest.raises(SystemExit) as exit_:
        _console_level(parser, parser.parse_args(["-q", "config", "-v"]))
    assert exit_.value.code == 2 and "-q/--quiet and -v/--verbose contradict" in capsys.readouterr().err


def test_logging_options_after_the_command_in_a_child():
    """`koopgait config --explain KEY -q`: -q after the subcommand is accepted; the explanation is printed."""
    done = koopgait("config", "--explain", "perception.depth.voxel_size_m", "-q")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout.splitlines() == ["perception.depth.voxel_size_m: Voxel downsampling (0: none).",
                                        "  type: a number, must be >= 0", "  default: 0.01"]


def test_debug_after_the_command_shows_the_traceback(tmp_path):
    missing = tmp_path / "missing"
    plain = koopgait("inspect", str(missing))
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    assert plain.stderr.count("\n") == 1 and plain.stderr.startswith(f"koopgait: error: {missing}")
    for argv in (["inspect", str(missing), "--debug"], ["--debug", "inspect", str(missing)]):
        done = koopgait(*argv)
        assert done.returncode != 0
        assert "Traceback (most recent call last)" in done.stderr and "RecordingError" in done.stderr, argv


def test_help_is_for_users_and_lists_the_exit_codes():
    text = _parser().format_help()
    assert "RealSense D435 depth camera" in " ".join(text.split()) and "parse, load, call" not in text
    codes = [line.split()[0] for line in text.split("exit codes:\n")[1].splitlines() if line[:5].strip()]
    assert codes == [str(code) for code, _ in errors.EXIT_CODES] == ["0", "1", "2", "3", "4", "130"]
    documented = {code for code, _ in errors.EXIT_CODES}
    classes = [errors.KoopgaitError, errors.InputError, errors.OutputError, errors.ConfigError,
               errors.RecordingError, errors.HelperProcessError, errors.MissingExtraError,
               errors.NotImplementedStageError, errors.CameraLostError]
    assert {c.exit_code for c in classes} <= documented


def test_interrupted_exits_130(capsys):
    def interrupted():
        raise KeyboardInterrupt

    assert errors.run_cli(interrupted, debug=False) == 130
    assert capsys.readouterr().err == "koopgait: interrupted\n"


# --------------------------------------------------------------------------------------------------
# config --explain


def test_explain_a_key_reads_its_docstring():
    text = explain("outputs.export_units")
    assert text == ("outputs.export_units: Units of joints.trc and joints.c3d.\n"
                    "  type: one of mm, m\n  default: mm\n")
    ranged = explain("perception.depth.min_points")
    assert "type: an integer, must be >= 1" in ranged and f"default: {Config().perception.depth.min_points}" in ranged


def test_explain_shows_the_value_where_it_differs():
    config = load_config(None, ["perception.depth.voxel_size_m=0.02"])
    assert explain("perception.depth.voxel_size_m", config).endswith("  default: 0.01\n  value here: 0.02\n")
    assert "value here" not in explain("perception.depth.voxel_size_m", Config())


def test_explain_a_continued_docstring_gives_the_whole_sentence():
    text = explain("perception.depth.sor_std_ratio")
    assert text.startswith("perception.depth.sor_std_ratio: [sor_neighbors] Statistical outlier removal: "
                           "neighbours per point ... [sor_std_ratio] ... and the mean-distance threshold")


def test_explain_a_section_lists_every_key_in_one_line_each():
    lines = explain("perception.depth").splitlines()
    assert lines[0] == ("perception.depth: Perception: the Open3D depth stages and joint depth sampling "
                        "(perception/depth.py).")
    names = [f.name for f in dataclasses.fields(DepthStageConfig)]
    assert [line.split()[0] for line in lines[1:]] == names
    voxel = next(line for line in lines if line.split()[0] == "voxel_size_m")
    assert voxel.split(None, 1)[1] == "Voxel downsampling (0: none). (default 0.01)"
    assert next(line for line in lines if line.split()[0] == "calibration").split()[1] == "(section)"


def test_every_documented_field_is_read():
    """The docstrings come from the source: a field with one, a field without one, a class's own."""
    docs = field_docs()
    assert docs["DepthStageConfig"]["voxel_size_m"] == "Voxel downsampling (0: none)."
    assert "width_px" not in docs["DepthCameraConfig"]
    assert sum(len(v) for v in docs.values()) > 200
    hints = typing.get_type_hints(Config)
    assert set(hints) <= set(docs["Config"]) | {f.name for f in dataclasses.fields(Config)}


@pytest.mark.parametrize("key, close", [
    ("perception.depth.voxel_size", "perception.depth.voxel_size_m"),
    ("perception.dept.voxel_size_m", "perception.depth.voxel_size_m"),
    ("voxel_size_m", "perception.depth.voxel_size_m"),
    ("outputs.report_dpix", "outputs.report_dpi"),
])
def test_explain_an_unknown_key_names_close_matches(key, close, capsys):
    assert main(["config", "--explain", key]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"koopgait: error: --explain: unknown config key '{key}'; close matches: ")
    assert close in err.split("close matches: ")[1].rstrip().split(", ")


def test_explain_with_no_close_match_lists_the_sections(capsys):
    assert main(["config", "--explain", "zzz"]) == 2
    assert capsys.readouterr().err == ("koopgait: error: --explain: unknown config key 'zzz'; sections: simulator, "
                                       "perception, learning, fusion, batch, live, outputs\n")


def test_config_without_explain_prints_the_yaml(capsys):
    assert main(["config", "--builtin"]) == 0
    assert capsys.readouterr().out == (ROOT / "configs" / "default.yaml").read_text()
