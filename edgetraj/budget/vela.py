"""Arm's Vela compiler as a judge: run it on a .tflite, read what it writes (summary CSV,
per-layer CSV, the CPU-fallback reasons in its log) and its bundled vela.ini (system configs
and memory modes). Standard library only: Vela itself is the `npu` extra's `ethos-u-vela`,
run as a subprocess of this interpreter (`python -m ethosu.vela`), and located without
importing it.

Files, for `vela NET.tflite --output-dir D` (Vela 5.2):
  D/NET_vela.tflite                  the compiled model (NPU custom op + CPU ops)
  D/NET_summary_<system_config>.csv  one header row and one value row
  D/NET_per-layer.csv                one row per op (with --verbose-performance)
"""

from __future__ import annotations

import configparser
import csv
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

from edgetraj.errors import EdgetrajError

VELA_COMMAND = [sys.executable, "-m", "ethosu.vela"]
# Vela's defaults when no system config / memory mode is given
# (architecture_features._set_default_sys_config / _set_default_mem_mode)
DEFAULTS = {
    "ethos-u55": ("Ethos_U55_High_End_Embedded", "Shared_Sram"),
    "ethos-u65": ("Ethos_U65_Client_Server", "Dedicated_Sram_384KB"),
    "ethos-u85": ("Ethos_U85_SYS_DRAM_Mid", "Dedicated_Sram_384KB"),
}
AXI_BYTES_PER_CYCLE = {"ethos-u55": 8, "ethos-u65": 16, "ethos-u85": 16}
# summary columns that are text; the others are numbers
_TEXT = {"experiment", "network", "accelerator_configuration", "system_config",
         "memory_mode", "weights_storage_area", "feature_map_storage_area"}
_LAYER_NUMBERS = {"Staging Usage", "Peak% (Staging)", "Op Cycles", "Network% (cycles)", "NPU",
                  "SRAM AC", "DRAM AC", "OnFlash AC", "OffFlash AC", "MAC Count",
                  "Network% (MAC)", "Util% (MAC)"}
_CPU_WARNING = re.compile(r"^Warning \(supported operators\) operator: (\S+), ofm: '(.*)'$")


def vela_available() -> bool:
    return importlib.util.find_spec("ethosu") is not None


def vela_ini_path() -> Path:
    """The vela.ini that ships with ethos-u-vela (`ethosu` is a namespace package)."""
    spec = importlib.util.find_spec("ethosu")
    if spec is None or not spec.submodule_search_locations:
        raise EdgetrajError("Vela is not installed: pip install 'edgetraj[npu]'")
    return Path(list(spec.submodule_search_locations)[0]) / "config_files" / "Arm" / "vela.ini"


def vela_version() -> str:
    """The installed ethos-u-vela's version (what `vela --version` prints)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ethos-u-vela")
    except PackageNotFoundError:
        raise EdgetrajError("Vela is not installed: pip install 'edgetraj[npu]'") from None


def run_vela(tflite: Path, accelerator: str, out_dir: Path, system_config: str | None = None,
             memory_mode: str | None = None) -> dict:
    """Compile `tflite` for `accelerator` (e.g. ethos-u55-256) into `out_dir`; returns the
    record export.json keeps (`vela_record`) plus the paths of Vela's files. A Vela failure
    is one EdgetrajError line with Vela's last message."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = VELA_COMMAND + [str(tflite), "--accelerator-config", accelerator,
                          "--output-dir", str(out_dir), "--show-cpu-operations",
                          "--verbose-performance"]
    if system_config or memory_mode:
        cmd += ["--config", str(vela_ini_path())]
    if system_config:
        cmd += ["--system-config", system_config]
    if memory_mode:
        cmd += ["--memory-mode", memory_mode]
    res = subprocess.run(cmd, capture_output=True, text=True)
    log = res.stdout + res.stderr
    net = tflite.stem
    (out_dir / f"{net}_vela.log").write_text(log)
    if res.returncode != 0:
        last = [ln for ln in log.splitlines() if ln.strip()][-1:] or ["no output"]
        raise EdgetrajError(f"{tflite}: Vela failed for {accelerator} (exit "
                            f"{res.returncode}): {last[0].strip()}")
    summary = next(out_dir.glob(f"{net}_summary_*.csv"))
    record = vela_record(read_summary(summary), read_per_layer(out_dir / f"{net}_per-layer.csv"),
                         log)
    record["files"] = {"summary_csv": summary, "per_layer_csv": out_dir / f"{net}_per-layer.csv",
                       "compiled": out_dir / f"{net}_vela.tflite",
                       "log": out_dir / f"{net}_vela.log"}
    return record


def vela_record(s: dict, layers: list[dict], log: str) -> dict:
    """What export.json says per compiled model: placement (with the CPU ops' reasons),
    MACs, cycles, time, memory, and the system config it was estimated for."""
    counts = op_counts(log)
    return {
        "accelerator": s["accelerator_configuration"], "system_config": s["system_config"],
        "memory_mode": s["memory_mode"], "core_clock_hz": s["core_clock"],
        "weights_in": s["weights_storage_area"], "feature_maps_in": s["feature_map_storage_area"],
        "npu_ops": counts["npu"], "cpu_ops": counts["cpu"],
        "cpu_op_types": sorted(set(counts["cpu_ops"])),
        "cpu_fallbacks": cpu_fallbacks(log),
        "macs": int(s["nn_macs"]),
        "npu_macs": int(sum(r["MAC Count"] for r in layers if r["Target"] == "NPU")),
        "cycles_total": int(s["cycles_total"]), "cycles_npu": int(s["cycles_npu"]),
        "inference_time_ms": 1e3 * s["inference_time"],
        "sram_used_bytes": int(1024 * s["sram_memory_used"]),
        "dram_used_bytes": int(1024 * s["dram_memory_used"]),
        "off_chip_flash_used_bytes": int(1024 * s["off_chip_flash_memory_used"]),
        "on_chip_flash_used_bytes": int(1024 * s["on_chip_flash_memory_used"]),
        "original_weight_bytes": int(s["total_original_weights"]),
        "encoded_weight_bytes": int(s["total_npu_encoded_weights"]),
    }


def read_summary(path: Path) -> dict:
    """NET_summary_<sys>.csv -> {column: value}. Units: core_clock Hz, *_bandwidth GiB/s
    (printed "GB/s"), inference_time s, *_memory_used KiB, *_bytes bytes, cycles_* NPU
    cycles, nn_macs MACs, arena_cache_size bytes."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2:
        raise EdgetrajError(f"{path}: Vela summary without a value row")
    return {k: (v if k in _TEXT else float(v)) for k, v in zip(rows[0], rows[1], strict=True)}


def read_per_layer(path: Path) -> list[dict]:
    """NET_per-layer.csv -> one dict per row. Op Cycles = max(NPU, SRAM AC, DRAM AC,
    OnFlash AC, OffFlash AC) (access cycles per memory); their sum is cycles_total; a
    fused activation is a row of its own with 0 cycles; Name is the TFLite ofm tensor."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: (float(v) if k in _LAYER_NUMBERS and v not in ("", None) else v)
             for k, v in r.items()} for r in rows]


def cpu_fallbacks(log: str) -> list[dict]:
    """--show-cpu-operations output -> [{op, ofm, reason, detail}], one per op Vela leaves on
    the CPU (its "Reason:" line and the constraint line after it)."""
    lines, out = log.splitlines(), []
    for k, line in enumerate(lines):
        m = _CPU_WARNING.match(line.strip())
        if m:
            nxt = [ln.strip() for ln in lines[k + 1:k + 3]] + ["", ""]
            out.append({"op": m[1], "ofm": m[2], "reason": nxt[0].removeprefix("Reason: "),
                        "detail": nxt[1]})
    return out


def op_counts(log: str) -> dict:
    """'CPU operators = 3 (...)' / 'NPU operators = ...' (original TFLite ops with
    --show-cpu-operations) and the per-op listing ('   CPU: TYPE = NAME ...')."""
    counts: dict = {}
    for kind in ("CPU", "NPU"):
        m = re.search(rf"^{kind} operators = (\d+)", log, re.M)
        counts[kind.lower()] = int(m[1]) if m else 0
        counts[f"{kind.lower()}_ops"] = re.findall(rf"^\s+{kind}: (\S+) = ", log, re.M)
    return counts


# ---- vela.ini ---------------------------------------------------------------------------

def read_vela_ini(path: Path | None = None) -> tuple[dict, dict]:
    """(system configs, memory modes) of a vela.ini as dicts of floats and strings,
    `inherit` resolved."""
    cp = configparser.ConfigParser()
    cp.optionxform = str  # keep Vela's capitalisation (Sram_clock_scale)
    if not cp.read(path or vela_ini_path()):
        raise EdgetrajError(f"{path}: cannot read vela.ini")

    def section(name: str) -> dict:
        d = dict(cp[name])
        parent = d.pop("inherit", None)
        return {**(section(parent) if parent else {}), **d}

    def value(v: str):
        try:
            return float(v)
        except ValueError:
            return v

    systems: dict = {}
    modes: dict = {}
    for name in cp.sections():
        kind, _, short = name.partition(".")
        table = {"System_Config": systems, "Memory_Mode": modes}.get(kind)
        if table is not None:
            table[short] = {k: value(v) for k, v in section(name).items()}
    return systems, modes


def memory_model(accelerator: str, system_config: str | None = None,
                 memory_mode: str | None = None, path: Path | None = None) -> dict:
    """What a time model needs from vela.ini for e.g. "ethos-u55-256": the clock, each
    memory's bytes per NPU cycle (AXI bytes/cycle x ports used x clock scale, as Vela) and
    latency, and where the memory mode puts the weights, the feature maps and the cache."""
    family = accelerator.rsplit("-", 1)[0]
    system_config = system_config or DEFAULTS[family][0]
    memory_mode = memory_mode or DEFAULTS[family][1]
    systems, modes = read_vela_ini(path)
    if system_config not in systems or memory_mode not in modes:
        raise EdgetrajError(f"vela.ini: no system config {system_config!r} / memory mode "
                            f"{memory_mode!r}")
    s, m = systems[system_config], modes[memory_mode]
    ports = {"Axi0": s["axi0_port"], "Axi1": s["axi1_port"]}
    memories = {}
    for mem in sorted(set(ports.values())):
        memories[mem] = {
            "bytes_per_cycle": AXI_BYTES_PER_CYCLE[family] * s.get(f"{mem}_ports_used", 1.0)
            * s.get(f"{mem}_clock_scale", 1.0),
            "read_latency": s.get(f"{mem}_read_latency", 0.0),
            "write_latency": s.get(f"{mem}_write_latency", 0.0)}
    return {"system_config": system_config, "memory_mode": memory_mode,
            "core_clock_hz": s["core_clock"], "memories": memories,
            "weights_in": ports[m["const_mem_area"]], "feature_maps_in": ports[m["arena_mem_area"]],
            "cache_in": ports[m["cache_mem_area"]],
            "arena_cache_bytes": m.get("arena_cache_size")}
