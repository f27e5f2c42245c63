"""Device profiles: plain TOML data, shipped in `devices/` or given as a file by the user.

A profile has an optional `[accelerator]` (peak INT8 TOPS, a sustained-utilisation factor,
the precisions and ONNX op types it runs, optionally the conv kernel sizes it supports), a
`[host_cpu]` that runs everything else (sustained GOPS, optionally a separate int8 rate),
and `[memory]` (SRAM for activations, flash for weights). Each shipped file says in a
comment where its numbers come from and which ones are assumptions.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from edgetraj.errors import EdgetrajError

DEVICES_DIR = Path(__file__).resolve().parent / "devices"
DEFAULT_DEVICE = "generic-npu-1tops"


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
                "sram_bytes": self.sram_bytes, "flash_bytes": self.flash_bytes}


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
    return Device(
        name=name, description=_field(path, d, "", "description", str, False, name),
        source=str(path), peak_int8_tops=tops, utilisation=util,
        precisions=tuple(precisions), supported_ops=frozenset(ops),
        conv_kernel_sizes=tuple(kernels) if kernels is not None else None,
        cpu_name=_field(path, cpu, "host_cpu", "name", str, False, "host CPU"),
        cpu_gops=gops, cpu_gops_int8=_field(path, cpu, "host_cpu", "gops_int8", float, False,
                                            gops),
        sram_bytes=_field(path, mem, "memory", "sram_bytes", int),
        flash_bytes=_field(path, mem, "memory", "flash_bytes", int))
