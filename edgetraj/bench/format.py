"""`edgetraj bench` results for people: a fixed-width table or markdown, each followed by
the settings and environment the figures were measured under."""

from __future__ import annotations

from pathlib import Path

_COLUMNS = (("p50 ms", "p50_ms"), ("p90 ms", "p90_ms"), ("p99 ms", "p99_ms"),
            ("mean ms", "mean_ms"), ("std ms", "std_ms"), ("min ms", "min_ms"),
            ("runs", "runs"), ("per s", "throughput_per_s"), ("p50 ratio", "ratio_p50"),
            ("round ratio", "ratio_per_round_median"))


def _cells(m: dict) -> list[str]:
    out = []
    for _, k in _COLUMNS:
        v = m[k]
        out.append(str(v) if k == "runs" else f"{v:.3f}" if k.startswith("ratio") or
                   k.endswith("_ms") else f"{v:.1f}")
    return out


def cpu_flags(env: dict) -> str:
    """The CPU flags of a result's environment that are present ("avx2 avx512_vnni")."""
    return " ".join(k for k, v in env["cpu"]["flags"].items() if v) or "none"


def _feed(io_binding) -> str:
    """The ORT feed setting: True, False, or {kind: bool} (the per-kind default)."""
    if isinstance(io_binding, dict):
        on = [k for k, v in io_binding.items() if v]
        return f"IO binding for {' and '.join(on)} models, else sess.run" if on else "sess.run"
    return "IO binding" if io_binding else "sess.run"


def _summary_lines(result: dict) -> list[str]:
    env, s, mem = result["environment"], result["settings"], result["memory"]
    flags = cpu_flags(env)
    lines = [
        f"cpu: {env['cpu']['model']} (flags: {flags}); cores used {env['cores_used']} of "
        f"{env['machine_cores']}",
        f"onnxruntime {env['onnxruntime']}, torch {env['torch'] or '-'}, openvino "
        f"{env['openvino'] or '-'}; threads {s['threads']} (ORT intra-op {s['threads']}, "
        f"inter-op 1, sequential, opt level ALL, spinning {'on' if s['ort_spinning'] else 'off'}"
        f", {_feed(s.get('ort_io_binding'))}; OpenVINO one stream, "
        f"pinned, hint {s.get('openvino_hint', '-')})",
        f"batch {s['batch']}, warm-up {s['warmup']}, runs {s['runs']}; inputs: {s['inputs']}; "
        f"load average at the end {env.get('load_average_1m', '-')}",
        f"peak RSS {mem['peak_rss_mb']} MB; RSS after warm-up {mem['rss_after_warmup_mb']} MB, "
        f"at end {mem['rss_end_mb']} MB (growth {mem['rss_growth_after_warmup_mb']:+.1f} MB, "
        f"in the second half {mem['rss_growth_second_half_mb']:+.2f} MB)",
        f"ratios are to {result['reference']}: 'p50 ratio' = p50 / its p50, 'round ratio' = "
        f"median over rounds of this run's time / its time in the same round",
    ]
    lines += [f"skipped {k['name']}: {k['reason']}" for k in result["skipped"]]
    return lines + _conclusion_lines(result)


def _conclusion_lines(result: dict) -> list[str]:
    """The e2e ratios and the fastest runtime per model (absent keys: an older result)."""
    lines = [f"end to end: {e['push']} p50 {e['push_p50_ms']:.3f} ms = {e['ratio_p50']:.2f}x "
             f"{e['model']} ({e['model_p50_ms']:.3f} ms; round ratio "
             f"{e['ratio_per_round_median']:.2f}; goal <= {e['goal_ratio']}x: "
             f"{'met' if e['met'] else 'NOT met'}); split: preprocess {e['preprocess_p50_ms']:.3f}"
             f" ms ({e['preprocess_to_model_p50']:.2f}x the model), model "
             f"{e['model_p50_ms']:.3f} ms, rest {e['rest_p50_ms']:+.3f} ms"
             for e in result.get("e2e", [])]
    for path, f in result.get("fastest_runtime", {}).items():
        others = ", ".join(f"{n} {v:.3f} ms" for n, v in f["candidates"].items()
                           if n != f["runner"])
        lines.append(f"fastest runtime on this host for {Path(path).name}: {f['runtime']} "
                     f"({f['runner']}, p50 {f['p50_ms']:.3f} ms"
                     + (f"; {others}, {f['runner_up_ratio_p50']:.2f}x slower)" if others
                        else "; the only runtime timed)"))
    return lines


def format_table(result: dict) -> str:
    """A fixed-width table for people, then the settings and environment."""
    head = ["model"] + [c for c, _ in _COLUMNS]
    rows = [[m["name"]] + _cells(m) for m in result["models"]]
    widths = [max(len(r[k]) for r in [head] + rows) for k in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(w) if k == 0 else c.rjust(w)  # noqa: E731
                              for k, (c, w) in enumerate(zip(r, widths, strict=True)))
    return "\n".join([fmt(head), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]
                     + [""] + _summary_lines(result))


def format_markdown(result: dict) -> str:
    """The same as a markdown table (for benchmarks/results and pull requests)."""
    head = ["model"] + [c for c, _ in _COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1))
             + "|"]
    lines += ["| " + " | ".join([m["name"]] + _cells(m)) + " |" for m in result["models"]]
    return "\n".join(lines + [""] + [f"- {ln}" for ln in _summary_lines(result)]) + "\n"
