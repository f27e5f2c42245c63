"""`edgetraj bench` results for people: a fixed-width table or markdown, each followed by
the settings and environment the figures were measured under."""

from __future__ import annotations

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


def _summary_lines(result: dict) -> list[str]:
    env, s, mem = result["environment"], result["settings"], result["memory"]
    flags = " ".join(k for k, v in env["cpu"]["flags"].items() if v) or "none"
    lines = [
        f"cpu: {env['cpu']['model']} (flags: {flags}); cores used {env['cores_used']} of "
        f"{env['machine_cores']}",
        f"onnxruntime {env['onnxruntime']}, torch {env['torch'] or '-'}, openvino "
        f"{env['openvino'] or '-'}; threads {s['threads']} (ORT intra-op {s['threads']}, "
        f"inter-op 1, sequential, opt level ALL, spinning {'on' if s['ort_spinning'] else 'off'})",
        f"batch {s['batch']}, warm-up {s['warmup']}, runs {s['runs']}; inputs: {s['inputs']}; "
        f"load average at the end {env.get('load_average_1m', '-')}",
        f"peak RSS {mem['peak_rss_mb']} MB; RSS after warm-up {mem['rss_after_warmup_mb']} MB, "
        f"at end {mem['rss_end_mb']} MB (growth {mem['rss_growth_after_warmup_mb']:+.1f} MB, "
        f"in the second half {mem['rss_growth_second_half_mb']:+.2f} MB)",
        f"ratios are to {result['reference']}: 'p50 ratio' = p50 / its p50, 'round ratio' = "
        f"median over rounds of this run's time / its time in the same round",
    ]
    lines += [f"skipped {k['name']}: {k['reason']}" for k in result["skipped"]]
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
