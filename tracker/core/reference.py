"""The scenario reference: every key with its unit, default, allowed values and meaning.

Generated from the dataclass field metadata of :mod:`tracker.core.scenario` (the
same metadata that validates scenarios), printed by ``tracker keys`` and written to
``docs/scenarios.md`` by ``tracker keys --markdown > docs/scenarios.md``.
"""

from __future__ import annotations

import math
from typing import Any

from tracker.core import scenario as scenario_mod
from tracker.core.scenario import KeySpec

REGENERATE = "python -m tracker keys --markdown > docs/scenarios.md"


def _default(spec: KeySpec) -> str:
    v = spec.default
    if spec.kind == "array":
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


def _range(spec: KeySpec) -> str:
    """Allowed values, compact: ``(0, 100]``, ``{"cv", "ctrv"}``."""
    if spec.kind in ("float", "int"):
        lo = f"{'(' if spec.lo_open else '['}{scenario_mod._num(spec.lo)}"
        hi = f"{scenario_mod._num(spec.hi)}{')' if spec.hi_open else ']'}"
        text = f"{lo}, {hi}"
        if spec.kind == "int":
            text += " integer"
        return text + (f", or inf: {spec.inf}" if spec.inf else "")
    if spec.kind == "bool":
        return "true, false"
    if spec.kind == "str":
        if spec.choices:
            return ", ".join(f'"{c}"' for c in spec.choices)
        return f"text, at most {spec.max_len} characters" + (", one line"
                                                             if spec.single_line else "")
    if spec.kind == "array":
        return f"at most {spec.max_items} tables"
    return ""


def _sections() -> list[tuple[KeySpec | None, list[KeySpec]]]:
    """(table spec or None for the top level, its scalar keys), in declaration order."""
    specs = scenario_mod.key_specs()
    tables = [None] + [s for s in specs if s.kind in ("table", "array")]
    out = []
    for t in tables:
        prefix = "" if t is None else t.path + ("[]." if t.kind == "array" else ".")
        keys = [s for s in specs if s.kind not in ("table", "array") and
                s.path.startswith(prefix) and "." not in s.path[len(prefix):]]
        arrays = [s for s in specs if s.kind == "array" and s.path.startswith(prefix)
                  and "." not in s.path[len(prefix):]]
        out.append((t, keys + arrays))
    return out


def _heading(t: KeySpec | None) -> str:
    if t is None:
        return "Top level"
    return f"[[{t.path}]]" if t.kind == "array" else f"[{t.path}]"


def _short(spec: KeySpec, prefix: str) -> str:
    return spec.path[len(prefix):] if spec.path.startswith(prefix) else spec.path


def markdown() -> str:
    """docs/scenarios.md: a table of keys per scenario table."""
    lines = [
        "# Scenario keys",
        "",
        "<!-- Generated from the field metadata in tracker/core/scenario.py; do not edit.",
        f"     Regenerate: {REGENERATE} -->",
        "",
        "Every key of a scenario TOML file, with its unit, default, allowed values and",
        "meaning. Every key has a default (an empty file is a scenario); unknown keys are",
        "errors. Units are SI and the key names carry them (`_m`, `_s`, `_rad`, `_mps`,",
        "`_radps`, `_Nm`, `_hz`). Numbers must be finite unless the key says what `inf`",
        "means. Ranges: `[a, b]` includes both ends, `(a, b)` excludes them.",
        "",
        "Rules between keys: `physics.timestep_s` divides `sim.control_dt_s` a whole number",
        "of times; `1 / sensor.rate_hz` and `duration_s` are whole multiples of",
        "`sim.control_dt_s`; patches have `x_max_m > x_min_m` and `y_max_m > y_min_m`;",
        "`estimation.guidance_uses_estimate` needs `estimation.enabled` and the `exact`",
        "integrator. The physics world also checks that its robot model can carry the",
        "wheel geometry and that the wheel PI is stable (`tracker validate` runs both).",
        "",
        "Budget (one run): at most "
        f"{scenario_mod.MAX_CONTROL_STEPS:,} control steps (about 1 kB of memory each),",
        f"{scenario_mod.MAX_PHYSICS_STEPS:,} physics steps (control steps times",
        f"`sim.control_dt_s / physics.timestep_s`) and {scenario_mod.MAX_FILTER_UPDATES:,}",
        "filter updates (observations of the target and the landmarks). A scenario file",
        f"is a UTF-8 text file of at most {scenario_mod.MAX_SCENARIO_BYTES:,} bytes.",
        "",
        "`tracker keys` prints the same list; `tracker run S` writes `S`'s resolved",
        "scenario (every key) to `scenario.toml`.",
    ]
    for t, keys in _sections():
        if not keys:
            continue
        prefix = "" if t is None else t.path + ("[]." if t.kind == "array" else ".")
        lines += ["", f"## {_heading(t)}", ""]
        if t is not None and t.doc:
            lines += [_cell(t.doc), ""]
        lines += ["| key | unit | default | allowed | meaning |",
                  "|---|---|---|---|---|"]
        for k in keys:
            lines.append(f"| `{_short(k, prefix)}` | {k.unit or '-'} | `{_default(k)}` | "
                         f"{_cell(_range(k))} | {_cell(k.doc)} |")
    return "\n".join(lines) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def text() -> str:
    """The terminal form: a line per key (dotted path, unit, default, allowed, meaning)."""
    rows: list[tuple[Any, ...]] = []
    for spec in scenario_mod.key_specs():
        if spec.kind == "table":
            continue
        rows.append((spec.path, spec.unit or "-", _default(spec), _range(spec), spec.doc))
    w = [max(len(str(r[i])) for r in rows) for i in range(4)]
    return "\n".join(f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:<{w[2]}}  {r[3]:<{w[3]}}  {r[4]}"
                     for r in rows) + "\n"
