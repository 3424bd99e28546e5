"""Rig configuration: every parameter with its key, unit and range; the harness it implies.

A rig is a set of devices (node name -> :class:`~firmware_sim.base.Device` class), the
parameters they declare plus the rig's own (buses, links, seed), and the harness
built from those parameters. Configs are TOML; nested tables flatten to dotted keys::

    seed = 3
    [pmac]
    loop_hz = 752
    compensation = "deflection"
    [daq]
    sample_hz = 10000

An unknown key or an out-of-range value is refused, naming the key and the range.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.rig.specs import THESIS_RIG, RigSpec, load_class
from firmware_sim.base import Device, ParamError, Params, ParamValue
from protocols.wires import Harness


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, ParamValue]:
    """Nested TOML tables to dotted keys (``{"pmac": {"loop_hz": 752}}`` -> ``pmac.loop_hz``)."""
    out: dict[str, ParamValue] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        elif isinstance(v, list):
            raise ParamError(f"{key}: lists are not parameters (got {v!r})")
        else:
            out[key] = v
    return out


def parse_sets(items: Iterable[str]) -> dict[str, str]:
    """``key=value`` strings (from ``--set``) to a dict; refuse anything else clearly."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParamError(f"--set expects key=value, got {item!r} (e.g. --set pmac.loop_hz=752)")
        out[key.strip()] = value.strip()
    return out


#: The top-level table of a config file that is not parameters: which device runs on which
#: interface, or is external (bridge/rig/hardware.py reads it).
HARDWARE_TABLE = "hardware"


#: Deepest nesting of tables a rig config may have (``[hardware.pmac.buses]`` is 3).
MAX_TABLE_DEPTH = 8


def read_toml(path: Path | str) -> dict[str, Any]:
    """The TOML table of a config file, with one clear ParamError for any file that cannot be one.

    Refused: a missing file, a directory, an unreadable file, text that is not UTF-8 TOML,
    a number too long for Python to read, and tables nested deeper than
    :data:`MAX_TABLE_DEPTH` (also those too deep for the TOML parser itself).
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            table = tomllib.load(fh)
    except FileNotFoundError:
        raise ParamError(f"config file {path} does not exist (give the path of a rig TOML file)") from None
    except IsADirectoryError:
        raise ParamError(f"config {path} is a directory: give a rig TOML file") from None
    except OSError as exc:
        raise ParamError(f"config file {path} cannot be read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"config file {path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ParamError(f"config file {path} is not UTF-8 text (byte {exc.start}): is it a rig TOML file?") from None
    except ValueError:  # tomllib's own: an integer of more than Python's 4300 digits
        raise ParamError(f"config file {path} holds a number too long to read (thousands of digits): no "
                         "parameter is that large") from None
    except RecursionError:
        raise ParamError(f"config file {path} nests tables or arrays too deeply to read: a rig config has "
                         f"at most {MAX_TABLE_DEPTH} levels") from None
    _check_depth(table, path)
    return table


def _check_depth(table: Mapping[str, Any], path: Path) -> None:
    """Refuse tables nested deeper than MAX_TABLE_DEPTH (iteratively: no recursion limit to hit)."""
    stack: list[tuple[Any, str, int]] = [(table, "", 0)]
    while stack:
        node, prefix, depth = stack.pop()
        items = node.items() if isinstance(node, Mapping) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            if isinstance(v, Mapping | list):
                key = f"{prefix}{k}"
                if depth + 1 > MAX_TABLE_DEPTH:
                    raise ParamError(f"config file {path}: {key[:60]}{'…' if len(key) > 60 else ''} nests deeper "
                                     f"than {MAX_TABLE_DEPTH} levels: a rig config is flat tables of parameters")
                stack.append((v, key + ".", depth + 1))


def read_config(path: Path | str) -> dict[str, ParamValue]:
    """The parameter values of a config file, flat (``seed`` = ``run.seed``; the ``[hardware]``
    table is left to :mod:`bridge.rig.hardware`)."""
    table = read_toml(path)
    table.pop(HARDWARE_TABLE, None)
    if "seed" in table:
        table["run.seed"] = table.pop("seed")
    return flatten(table)


@dataclass
class Rig:
    """Validated parameters and the harness they imply."""

    spec: RigSpec
    params: Params
    harness: Harness
    #: the experiment whose presets built this rig ("" for a bare rig)
    experiment: str = ""

    def make_device(self, node: str) -> Device:
        if node not in self.spec.devices:
            raise ParamError(f"rig {self.spec.name!r} has no node {node!r} (nodes: {', '.join(self.spec.devices)})")
        cls = load_class(self.spec.devices[node])
        return cls(self.params, self.harness)

    def to_toml(self) -> str:
        """Every parameter, flat, as TOML (what node processes are started with)."""
        lines = [f"# hilbridge rig {self.spec.name}"]
        for k, v in sorted(self.params.as_dict().items()):
            lines.append(f'"{k}" = {_toml_value(v)}')
        return "\n".join(lines) + "\n"


    def config_toml(self, header: Sequence[str] = (), *, keys: Iterable[str] | None = None) -> str:
        """The rig as a commented config file (``--config`` reads it back to this rig).

        Nested tables (``[pmac]``, ``[bus.sensor]``), each key after a comment with its unit,
        range and meaning. Device seeds that follow ``run.seed`` are left out (they follow it
        again when read back, also under another ``--seed``). ``keys``: only these parameters
        (default: every one). ``header``: comment lines to begin with.
        """
        values = self.params.as_dict()
        seed = values.get("run.seed")
        wanted = set(values if keys is None else keys)
        keys = [k for k in sorted(wanted) if not (k.endswith(".seed") and k != "run.seed" and values[k] == seed)]
        lines = [f"# {h}" if h else "#" for h in header]
        # a key that is also a table's name (daq.capture and daq.capture.*) cannot sit in that
        # table: it goes first, as one quoted key (flattened back to the same dotted key)
        prefixes = {k.rpartition(".")[0] for k in values}
        tables: dict[str, list[tuple[str, str]]] = {}
        for k in keys:
            table, _, leaf = k.rpartition(".")
            if k in prefixes:
                tables.setdefault("", []).append((k, f'"{k}"'))
            else:
                tables.setdefault(table, []).append((k, leaf))
        for table in sorted(tables, key=lambda t: (t != "", t)):
            if lines:
                lines.append("")
            if table:
                lines.append(f"[{table}]")
            for key, leaf in tables[table]:
                d = self.params.decls[key]
                lines.append(f"# {d.doc} [{d.range_text().replace('range ', '')}]".replace("#  [", "# ["))
                lines.append(f"{leaf} = {_toml_value(values[key])}")
        return "\n".join(lines) + "\n"


def _toml_value(v: ParamValue) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def make_rig(
    spec: RigSpec = THESIS_RIG,
    *,
    presets: Mapping[str, ParamValue] | None = None,
    config: Path | str | None = None,
    values: Mapping[str, ParamValue] | None = None,
    seed: int | None = None,
    experiment: str = "",
) -> Rig:
    """Rig from defaults, then ``presets`` (an experiment's), a TOML file, explicit values, the seed.

    ``experiment`` names the experiment the presets belong to (node processes get it)."""
    decls = spec.declarations()
    merged: dict[str, ParamValue] = dict(presets or {})
    if config is not None:
        merged.update(read_config(config))
    merged.update(values or {})
    if seed is not None:
        merged["run.seed"] = seed
    params = Params(decls, merged)
    # One seed drives every device's random streams unless a device seed was set explicitly.
    for key in params.decls:
        if key.endswith(".seed") and key != "run.seed" and key not in merged:
            params.set(key, params["run.seed"])
    try:
        harness = spec.harness(params)
    except ValueError as exc:
        raise ParamError(f"the parameters give an invalid harness: {exc}") from exc
    return Rig(spec, params, harness, experiment)
