"""Device profiles: plain TOML data, shipped in `devices/` or given as a file by the user.

A profile has an optional `[accelerator]` (peak INT8 TOPS, a sustained-utilisation factor,
the precisions and ONNX op types it runs, optionally the conv kernel sizes it supports), a
`[host_cpu]` that runs everything else (sustained GOPS, optionally a separate int8 rate),
and `[memory]` (SRAM for activations, flash for weights). `int8_recipe` names how an
export for this device quantizes its ONNX files (INT8_RECIPES). An Arm Ethos-U profile also
has `[vela]`: what Vela's system config holds (accelerator configuration, clock, the bytes
per NPU cycle of each memory) and its memory modes (where weights and feature maps live),
from which `budget` times each layer as Vela does (verdict.py). Each shipped file says in a
comment where its numbers come from and which ones are assumptions.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from edgetraj.errors import EdgetrajError

DEVICES_DIR = Path(__file__).resolve().parent / "devices"
DEFAULT_DEVICE = "generic-npu-1tops"
# INT8 recipes an export can follow (export.pipeline maps them onto ORT's quantizer):
# activation type, symmetric activations, reduce_range (7-bit weights); weights are always
# int8, symmetric, per channel by default.
INT8_RECIPES = {
    "u8s8": {"activation_type": "uint8", "activation_symmetric": False, "reduce_range": False,
             "why": "x86 with VNNI: U8 activations, S8 weights at full range (MLAS U8S8)"},
    "u8s8-reduce-range": {
        "activation_type": "uint8", "activation_symmetric": False, "reduce_range": True,
        "why": "x86 without VNNI (AVX2 vpmaddubsw saturates 16-bit sums): 7-bit weights"},
    "s8s8": {"activation_type": "int8", "activation_symmetric": False, "reduce_range": False,
             "why": "Arm CPU / NPU (CMSIS-NN, TFLite, Vela): int8 activations, int8 symmetric "
                    "per-channel weights"},
}


@dataclass(frozen=True)
class VelaConfig:
    """What Vela's vela.ini holds for one system config (budget/vela.memory_model reads the
    same from the file): memories by name with their bytes per NPU cycle, and per memory
    mode where the weights and feature maps live (and the arena cache size, if any)."""

    accelerator: str                 # Vela's --accelerator-config, e.g. ethos-u55-256
    system_config: str
    memory_mode: str                 # the default mode (budget --memory-mode picks another)
    core_clock_hz: float
    memories: dict[str, float]       # memory -> bytes per NPU cycle
    memory_modes: dict[str, dict]    # mode -> {"weights": mem, "feature_maps": mem, ...}
    op_costs: dict[str, float]       # the time model's constants (verdict.npu_op_cycles)
    tflite_ops: frozenset[str]       # the TFLite operators Vela can place on the NPU

    @property
    def macs_per_cycle(self) -> int:
        return int(self.accelerator.rsplit("-", 1)[1])

    def mode(self, name: str | None = None) -> dict:
        name = name or self.memory_mode
        if name not in self.memory_modes:
            raise EdgetrajError(f"--memory-mode: {name!r} is not one of "
                                f"{', '.join(self.memory_modes)} ({self.system_config})")
        return self.memory_modes[name] | {"name": name}


@dataclass(frozen=True)
class Device:
    name: str
    description: str
    source: str  # the file it was read from
    peak_int8_tops: float  # 0 when there is no accelerator
    utilisation: float
    precisions: tuple[str, ...]
    supported_ops: frozenset[str]
    conv_kernel_sizes: tuple[int, ...] | None
    cpu_name: str
    cpu_gops: float
    cpu_gops_int8: float
    sram_bytes: int
    flash_bytes: int
    int8_recipe: str = "u8s8"
    vela: VelaConfig | None = None
    dynamic_quantization: bool = True  # runs ORT's dynamically quantized ops (Ethos-U: no)

    @property
    def has_accelerator(self) -> bool:
        return self.peak_int8_tops > 0

    @property
    def effective_tops(self) -> float:
        return self.peak_int8_tops * self.utilisation

    def summary(self) -> dict:
        return {"name": self.name, "description": self.description, "source": self.source,
                "peak_int8_tops": self.peak_int8_tops, "utilisation": self.utilisation,
                "effective_tops": self.effective_tops, "host_cpu": self.cpu_name,
                "host_cpu_gops": self.cpu_gops, "host_cpu_gops_int8": self.cpu_gops_int8,
                "sram_bytes": self.sram_bytes, "flash_bytes": self.flash_bytes,
                "int8_recipe": self.int8_recipe,
                "vela": None if self.vela is None else {
                    "accelerator": self.vela.accelerator,
                    "system_config": self.vela.system_config,
                    "memory_mode": self.vela.memory_mode,
                    "core_clock_hz": self.vela.core_clock_hz,
                    "memory_bytes_per_cycle": self.vela.memories}}


def shipped_devices() -> list[str]:
    return sorted(p.stem for p in DEVICES_DIR.glob("*.toml"))


def load_device(name_or_file: str | Path = DEFAULT_DEVICE) -> Device:
    """A shipped profile by name (e.g. `ethos-u55-256`) or a TOML file of the same shape."""
    text = str(name_or_file)
    path = Path(text)
    if not (path.suffix == ".toml" or path.exists()):
        path = DEVICES_DIR / f"{text}.toml"
        if not path.is_file():
            raise EdgetrajError(f"--device: unknown device {text!r}; shipped: "
                                f"{', '.join(shipped_devices())} (or pass a .toml file)")
    if not path.is_file():
        raise EdgetrajError(f"{path}: no such device file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise EdgetrajError(f"{path}: not valid TOML: {e}") from None
    return _parse(path, data)


def _field(path, table: dict, section: str, key: str, kind, required=True, default=None,
           positive=True):
    where = f"{path}: [{section}] {key}" if section else f"{path}: {key}"
    if key not in table:
        if required:
            raise EdgetrajError(f"{where}: missing")
        return default
    value = table[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise EdgetrajError(f"{where}: must be {kind.__name__}, got {value!r}")
    if kind in (int, float) and positive and not value > 0:
        raise EdgetrajError(f"{where}: must be positive, got {value!r}")
    return value


def _parse(path: Path, d: dict) -> Device:
    name = _field(path, d, "", "name", str)
    acc = d.get("accelerator")
    cpu = d.get("host_cpu")
    mem = d.get("memory")
    for section, table in (("host_cpu", cpu), ("memory", mem)):
        if not isinstance(table, dict):
            raise EdgetrajError(f"{path}: [{section}]: missing")
    if acc is not None and not isinstance(acc, dict):
        raise EdgetrajError(f"{path}: [accelerator]: must be a table")
    if acc:
        tops = _field(path, acc, "accelerator", "peak_int8_tops", float)
        util = _field(path, acc, "accelerator", "utilisation", float)
        if util > 1:
            raise EdgetrajError(f"{path}: [accelerator] utilisation: must be at most 1, "
                                f"got {util}")
        ops = _field(path, acc, "accelerator", "supported_ops", list)
        precisions = _field(path, acc, "accelerator", "precisions", list, False, ["int8"])
        kernels = _field(path, acc, "accelerator", "conv_kernel_sizes", list, False)
        if not all(isinstance(o, str) for o in ops + precisions):
            raise EdgetrajError(f"{path}: [accelerator] supported_ops/precisions: must be "
                                "lists of strings")
        if kernels is not None and not all(isinstance(k, int) and k > 0 for k in kernels):
            raise EdgetrajError(f"{path}: [accelerator] conv_kernel_sizes: must be positive "
                                "integers")
    else:
        tops, util, ops, precisions, kernels = 0.0, 1.0, [], [], None
    gops = _field(path, cpu, "host_cpu", "gops", float)
    recipe = _field(path, d, "", "int8_recipe", str, False, "u8s8")
    if recipe not in INT8_RECIPES:
        raise EdgetrajError(f"{path}: int8_recipe: {recipe!r} is not one of "
                            f"{', '.join(INT8_RECIPES)}")
    return Device(
        name=name, description=_field(path, d, "", "description", str, False, name),
        source=str(path), peak_int8_tops=tops, utilisation=util,
        precisions=tuple(precisions), supported_ops=frozenset(ops),
        conv_kernel_sizes=tuple(kernels) if kernels is not None else None,
        cpu_name=_field(path, cpu, "host_cpu", "name", str, False, "host CPU"),
        cpu_gops=gops, cpu_gops_int8=_field(path, cpu, "host_cpu", "gops_int8", float, False,
                                            gops),
        sram_bytes=_field(path, mem, "memory", "sram_bytes", int),
        flash_bytes=_field(path, mem, "memory", "flash_bytes", int),
        int8_recipe=recipe, vela=_vela(path, d.get("vela")),
        dynamic_quantization=bool((acc or {}).get("dynamic_quantization", True)))


OP_COSTS = ("conv_utilisation", "conv_ofm_granule", "conv_cycles_per_op",
            "fc_weights_per_cycle", "fc_cycles_per_op",
            "encoded_bytes_per_channel", "add_cycles_per_element", "mul_cycles_per_element",
            "lut_cycles_per_op", "lut_cycles_per_element", "move_cycles_per_op",
            "move_cycles_per_element", "transpose_cycles_per_element",
            "pool_cycles_per_element")


def _op_costs(path: Path, v: dict) -> dict[str, float]:
    costs = _field(path, v, "vela", "op_costs", dict)
    return {k: _field(path, costs, "vela.op_costs", k, float, positive=False) for k in OP_COSTS}


def _vela(path: Path, v) -> VelaConfig | None:
    if v is None:
        return None
    if not isinstance(v, dict):
        raise EdgetrajError(f"{path}: [vela]: must be a table")
    mems = _field(path, v, "vela", "memories", dict)
    modes = _field(path, v, "vela", "memory_modes", dict)
    for name, bpc in mems.items():
        if not isinstance(bpc, (int, float)) or not bpc > 0:
            raise EdgetrajError(f"{path}: [vela.memories] {name}: must be a positive number")
    for name, mode in modes.items():
        for key in ("weights", "feature_maps"):
            if not isinstance(mode, dict) or mode.get(key) not in mems:
                raise EdgetrajError(f"{path}: [vela.memory_modes.{name}] {key}: must name "
                                    f"one of the memories {', '.join(mems)}")
    cfg = VelaConfig(
        accelerator=_field(path, v, "vela", "accelerator", str),
        system_config=_field(path, v, "vela", "system_config", str),
        memory_mode=_field(path, v, "vela", "memory_mode", str),
        core_clock_hz=_field(path, v, "vela", "core_clock_hz", float),
        memories={k: float(b) for k, b in mems.items()}, memory_modes=modes,
        op_costs=_op_costs(path, v),
        tflite_ops=frozenset(_field(path, v, "vela", "supported_tflite_ops", list)))
    cfg.mode()  # the default mode must be one of them
    return cfg
