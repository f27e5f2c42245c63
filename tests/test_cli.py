"""The CLI grammar itself (issue 18): named inputs only, --json everywhere and strict, help on
every option, one meaning of --streaming, and the exit codes 2 (user error), 3 (verdict
failed), 130 (ctrl-C) and 1 (a crash, i.e. a bug).

The grammar checks introspect the click command objects, so a verb or option added later is
checked too; the exit codes and the JSON are checked on real small inputs.
"""

from __future__ import annotations

import inspect
import json
import math
import re

import click
import numpy as np
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper

from edgetraj.atomic import to_json, write_json
from edgetraj.cli import (
    EXIT_CODES,
    EXIT_INTERRUPTED,
    EXIT_USER_ERROR,
    EXIT_VERDICT_FAILED,
    cli,
)
from edgetraj.testing import random_weight, save_graph

VERBS = sorted(cli.commands)


def strict_loads(text: str):
    """json.loads that refuses NaN, Infinity and -Infinity (Python accepts them by default)."""
    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def conv_model(path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 16, 16])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    conv = helper.make_node("Conv", ["x", "w"], ["y"], name="conv", pads=[1] * 4)
    return save_graph(path, [conv], [x], [y], [random_weight("w", 8, 3, 3, 3)])


# --- the grammar, from the command objects ----------------------------------------------

def test_all_eleven_verbs_are_checked():
    assert VERBS == ["ablate", "bench", "budget", "evaluate", "export", "inspect", "predict",
                     "report", "simulate", "sweep", "train"]


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_has_json_named_inputs_and_help_on_every_option(verb):
    cmd = cli.commands[verb]
    assert cmd.help and cmd.help.strip(), f"{verb}: no help"
    positional = [p.name for p in cmd.params if isinstance(p, click.Argument)]
    assert not positional, f"{verb}: positional inputs {positional}; use named options"
    options = {o: p for p in cmd.params if isinstance(p, click.Option) for o in p.opts}
    assert "--json" in options and options["--json"].is_flag, f"{verb}: no --json flag"
    undocumented = [p.opts[0] for p in cmd.params
                    if isinstance(p, click.Option) and not (p.help or "").strip()]
    assert not undocumented, f"{verb}: options without help: {undocumented}"


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_documents_the_exit_codes(verb):
    r = CliRunner().invoke(cli, [verb, "--help"])
    assert r.exit_code == 0, r.output
    assert "Exit codes:" in r.output
    for code, meaning in ((0, "success"), (1, "crash"), (2, "user error"),
                          (3, "the verdict failed"), (130, "interrupted")):
        assert re.search(rf"^\s+{code}\s+{meaning}", r.output, re.M), (verb, code)
    assert cli.commands[verb].epilog == EXIT_CODES


def test_streaming_is_only_ever_an_encoder_temporal_pair():
    with_pair = {}
    for verb, cmd in cli.commands.items():
        for p in cmd.params:
            if "--streaming" in p.opts:
                assert p.nargs == 2 and p.metavar == "ENCODER TEMPORAL" and not p.is_flag, verb
                with_pair[verb] = p.multiple
    assert with_pair == {"bench": True, "budget": False, "predict": False}
    export_opts = {o for p in cli.commands["export"].params for o in p.opts + p.secondary_opts}
    assert {"--streaming-models", "--no-streaming-models"} <= export_opts


def test_fps_is_the_target_rate_and_video_fps_the_video_rate():
    def opts(verb):
        return {o for p in cli.commands[verb].params for o in p.opts}

    assert "--fps" in opts("budget") and "--fps" not in opts("predict")
    assert "--video-fps" in opts("predict")


def test_int8_defaults_match_the_library():
    from edgetraj.export.pipeline import export_run
    from edgetraj.train.ablate import run_ablation

    for verb, fn in (("export", export_run), ("ablate", run_ablation)):
        (opt,) = [p for p in cli.commands[verb].params if p.name == "int8"]
        assert opt.default is inspect.signature(fn).parameters["int8"].default is True, verb
        assert opt.secondary_opts == ["--no-int8"], verb


# --- exit codes on real inputs -----------------------------------------------------------

@pytest.mark.parametrize("args", [
    ["inspect", "rec"],                              # a positional input: click's usage error
    ["budget", "model.onnx"],
    ["bench", "model.onnx"],
    ["ablate", "--data", "rec", "--config", "a.toml"],  # offered, then refused: gone
    ["export", "--run", "run", "--no-streaming"],    # the bool's old name
    ["predict", "--model", "m.onnx", "--data", "rec", "--fps", "5"],
])
def test_old_grammar_is_a_usage_error_exit_2(args):
    r = CliRunner().invoke(cli, args, prog_name="edgetraj")
    assert r.exit_code == EXIT_USER_ERROR == 2, r.output
    assert "Usage: edgetraj" in r.output and "Traceback" not in r.output


def test_user_error_is_one_line_naming_the_input_exit_2(tmp_path):
    missing = tmp_path / "nowhere"
    for args, names in ((["inspect", "--data", str(missing)], "nowhere"),
                        (["budget", "--model", str(missing / "m.onnx")], "m.onnx"),
                        (["bench"], "--model")):
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 2, (args, r.output)
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("edgetraj: error:"), r.output
        assert names in lines[0], (args, r.output)
    r = CliRunner().invoke(cli, ["predict", "--model", "m.onnx", "--data", "rec",
                                 "--video-fps", "0"])
    assert r.exit_code == 2 and "--video-fps" in r.output


def test_over_budget_is_exit_3_with_the_report_still_printed(tmp_path):
    model = conv_model(tmp_path / "conv.onnx")
    ok = CliRunner().invoke(cli, ["budget", "--model", str(model), "--fps", "10", "--json"])
    assert ok.exit_code == 0, ok.output
    assert strict_loads(ok.stdout)["within_budget_overall"] is True
    r = CliRunner().invoke(cli, ["budget", "--model", str(model), "--device", "rpi4-cpu",
                                 "--fps", "1e9", "--json"])
    assert r.exit_code == EXIT_VERDICT_FAILED == 3, r.output
    assert strict_loads(r.stdout)["within_budget_overall"] is False  # stdout: only the JSON
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("edgetraj: error:") and "over budget" in line and "conv.onnx" in line


def test_a_crash_is_exit_1_with_its_traceback_not_a_user_error(monkeypatch):
    import edgetraj.data.inspect_recording as inspect_module

    def bug(path, **kwargs):
        raise ZeroDivisionError("a bug in edgetraj")

    monkeypatch.setattr(inspect_module, "inspect_recording", bug)
    r = CliRunner().invoke(cli, ["inspect", "--data", "rec"])
    assert r.exit_code == 1 and isinstance(r.exception, ZeroDivisionError), r.output
    assert "edgetraj: error:" not in r.output  # not dressed up as the user's mistake


def test_ctrl_c_is_exit_130_not_a_crash(monkeypatch):
    import edgetraj.data.inspect_recording as inspect_module

    def interrupted(path, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(inspect_module, "inspect_recording", interrupted)
    r = CliRunner().invoke(cli, ["inspect", "--data", "rec"])
    assert r.exit_code == EXIT_INTERRUPTED == 130 and "interrupted" in r.output, r.output


# --- strict JSON -------------------------------------------------------------------------

def test_to_json_is_strict_and_numpy_safe(tmp_path):
    from pathlib import Path

    obj = {"nan": float("nan"), "inf": np.float32("inf"), "minus_inf": -math.inf,
           "f64": np.float64(0.25), "i64": np.int64(7), "flag": np.bool_(True),
           "array": np.array([[1.0, np.nan], [np.inf, 2.0]]), "tuple": (np.int32(1), 2.5),
           "path": Path("a/b"), np.int64(3): "numpy key", "none": None}
    text = to_json(obj)
    assert strict_loads(text) == {
        "nan": None, "inf": None, "minus_inf": None, "f64": 0.25, "i64": 7, "flag": True,
        "array": [[1.0, None], [None, 2.0]], "tuple": [1, 2.5], "path": "a/b",
        "3": "numpy key", "none": None}
    write_json(tmp_path / "x.json", obj)
    assert (tmp_path / "x.json").read_text() == text + "\n"
    with pytest.raises(TypeError, match="object"):
        to_json({"x": object()})


def nan_window_model(path):
    """The hand-built window model of test_runtime with its output multiplied by NaN: what a
    diverged model gives, so every prediction and metric of `predict` is NaN."""
    import onnx
    from test_runtime import make_window_model

    model = onnx.load(str(make_window_model(path)))
    g = model.graph
    out = g.output[0].name
    (last,) = [n for n in g.node if out in n.output]
    last.output[list(last.output).index(out)] = "finite"
    g.node.extend([
        helper.make_node("Constant", [], ["nan"], value=helper.make_tensor(
            "nan", TensorProto.FLOAT, [], [float("nan")])),
        helper.make_node("Mul", ["finite", "nan"], [out])])
    onnx.save(model, str(path))
    return path


def test_predict_json_of_a_nan_model_is_strict_with_null(synthetic_recording, tmp_path):
    model = nan_window_model(tmp_path / "nan.onnx")
    out = tmp_path / "pred"
    r = CliRunner().invoke(cli, ["predict", "--model", str(model), "--data",
                                 str(synthetic_recording), "--out", str(out), "--every", "0",
                                 "--json"])
    assert r.exit_code == 0, r.output
    res = strict_loads(r.stdout)
    assert res["predicted"] > 0 and res["with_truth"] > 0
    assert res["metrics"]["ade_m"] is None and res["metrics"]["fde_m"] is None
    saved = strict_loads((out / "predictions.json").read_text())  # the file writer alike
    assert saved["metrics"]["ade_m"] is None
    assert saved["per_frame"][0]["pred"][0] == [None, None]


@pytest.mark.parametrize("args", [
    ["predict", "--model", "m.onnx", "--data", "a", "--data", "b"],
    ["bench", "--model", "m.onnx", "--data", "a", "--data", "b"],
    ["export", "--run", "run", "--calib-data", "a", "--calib-data", "b"],
])
def test_a_one_recording_option_given_twice_is_refused(args):
    # click keeps the last of a repeated option silently; train's --data repeats, so users do
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    opt, verb = args[-2], args[0]
    assert r.output.strip() == f"edgetraj: error: {opt} given 2 times: {verb} takes one recording"
