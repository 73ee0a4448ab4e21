"""The one table of ``icndm_rti_settings``: every field's name, C type, length, rule and
documentation, from which the C struct (``icndm_rti.h``), its checks and error codes and the
defaults (``icndm_rti_data.c``), the ctypes mirror and the values by name are generated.

A field's rule is a C condition on ``v`` (the value, each element of an array) that may read
other fields as ``s->name``; ``when`` is the condition under which the rule is checked at all
(the monitor's fields only with the monitor on: the step does not read them otherwise). Each
field has its own return code of ``icndm_rti_init``, ``ICNDM_RTI_BAD_SETTING_<NAME>``
(:func:`code`), and ``icndm_rti_bad_setting(code)`` names the field and what it expects.
"""

from __future__ import annotations

import ctypes
import math
import textwrap
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from icndm_mpc._core.errors import ConfigError

__all__ = ["Field", "FIELDS", "FIRST_CODE", "code", "field_of_code", "ctypes_fields",
           "c_struct", "c_codes", "c_functions", "c_defaults", "pack", "flat_values",
           "refusal"]


@dataclass(frozen=True)
class Field:
    """One field of ``icndm_rti_settings``.

    Attributes
    ----------
    name
        The C and Python name.
    kind
        ``"int"`` or ``"real"`` (``icndm_rti_real``: double or float as generated).
    size
        ``None`` (a scalar) or the header's size symbol of an array (``"N"``, ``"NX"``,
        ``"NE"``).
    rule
        A C condition on ``v`` that holds for a valid value (``s->`` reads other fields).
    expect
        The rule in words, for the error messages.
    doc
        The header's comment.
    when
        A C condition under which the rule is checked (``None``: always).
    """

    name: str
    kind: str
    size: str | None
    rule: str
    expect: str
    doc: str
    when: str | None = None


_FLAG = ("v == 0 || v == 1", "0 or 1")
_POS_INT = ("v >= 1", "an int >= 1")
_NONNEG = ("v >= 0.0 && isfinite(v)", "a finite number >= 0")
_MON = "s->model_monitor"

#: The fields in their C order (the struct's layout: append, never reorder silently; the
#: layout check compares every offset by name).
FIELDS: tuple[Field, ...] = (
    Field("delay_compensation", "int", None, *_FLAG,
          "1: start the horizon at the one-step prediction"),
    Field("disturbance_estimator", "int", None, *_FLAG,
          "1: offset-free estimate of an additive disturbance"),
    Field("disturbance_gain", "real", None, "v > 0.0 && v <= 1.0", "in (0, 1]",
          "its filter constant in (0, 1]"),
    Field("max_failures", "int", None, *_POS_INT,
          "the max_failures-th failed QP in a row is an error (>= 1)"),
    Field("sqp_iterations", "int", None, "v >= 0", "an int >= 0",
          "extra SQP iterations per sample (>= 0; with a stop rule below on, the most)"),
    Field("sqp_tol", "real", None, "v >= 0.0", "a number >= 0",
          "stop when no input moves by more than this fraction of u_max between two iterates "
          "(0: rule off)"),
    Field("sqp_prediction_tol", "real", None, "v >= 0.0", "a number >= 0",
          "stop when the model's next state under the plan's first input is within this many "
          "A of the QP's linearised one, the first QP's included (0: rule off)"),
    Field("sqp_step_limit", "real", None, "v >= 0.0", "a number >= 0",
          "scale an SQP step back so that no input moves by more than this fraction of u_max "
          "(0: full steps)"),
    Field("osqp_eps_abs", "real", None, *_NONNEG, "OSQP's absolute tolerance (>= 0)"),
    Field("osqp_eps_rel", "real", None, "v >= 0.0 && isfinite(v) && (v > 0.0 || "
          "s->osqp_eps_abs > 0.0)", "a finite number >= 0, not 0 when osqp_eps_abs is",
          "OSQP's relative tolerance (>= 0; not both 0)"),
    Field("osqp_max_iter", "int", None, *_POS_INT, "ADMM iterations per QP (>= 1)"),
    Field("daqp_max_iter", "int", None, *_POS_INT,
          "DAQP iterations per QP (>= 1); a QP that needs more fails (the fallback), which "
          "bounds the step; the next sample goes on from the working set reached"),
    Field("plausibility_check", "int", None, *_FLAG, "1: screen the measurement (see above)"),
    Field("plausibility_factor", "real", None, "v >= 1.0 && isfinite(v)",
          "a finite number >= 1", "inflation of the reachable set (>= 1)"),
    Field("plausibility_margin", "real", None, *_NONNEG,
          "noise and model-error margin, per unit of I_MAX (>= 0)"),
    Field("sensor_range", "real", None, *_NONNEG,
          "largest plausible |y|, per unit of I_MAX (0: no range check)"),
    Field("max_implausible", "int", None, *_POS_INT,
          "the max_implausible-th y in a row out of reach: accepted (re-anchored); out of the "
          "sensor range: an error"),
    Field("plausibility_reach", "real", None, *_NONNEG,
          "the model's per-volt reach rho (A/V, >= 0; icndm_mpc's per_volt_reach, computed "
          "when the code was generated)"),
    Field("current_tightening", "real", "N", "v >= 0.0 && v < 1.0", "each in [0, 1)",
          "per step k = 1..N: 1 - ((I_MAX - c_k)/I_MAX)^2 of the certified tube, in [0, 1) "
          "(0: not tightened); the current rows' scaled upper bounds drop by their row scale "
          "times this"),
    Field("exogenous_max", "real", "NE", *_NONNEG[:1], "each a finite number >= 0",
          "largest plausible |w_j| (>= 0, 0: none)"),
    Field("exogenous_step", "real", "NE", *_NONNEG[:1], "each a finite number >= 0",
          "largest plausible change of w_j per sample since the last plausible w (>= 0, 0: no "
          "rate bound)"),
    # the runtime model monitor (see ICNDM_RTI_MSG_OUTSIDE_ENVELOPE; icndm_mpc computes these
    # from the model card as for its Python MPCs)
    Field("model_monitor", "int", None, *_FLAG,
          "1: the runtime model monitor runs (0: no verdict, no adaptive tube; its other "
          "fields are then not read); icndm_mpc computes its fields from the model card as for "
          "its Python MPCs"),
    Field("adaptive_tightening", "int", None, *_FLAG,
          "1: outside the envelope the tube grows (needs the tube)"),
    Field("monitor_window", "int", None, *_POS_INT, "samples of the averages (>= 1)", _MON),
    Field("monitor_alarm", "real", None, "v > 0.0 && v < 1.0", "in (0, 1)",
          "exceedance share of \"outside\", in (0, 1)", _MON),
    Field("monitor_w", "real", None, *_NONNEG,
          "the card's calibrated one-step bound w (A, >= 0)", _MON),
    Field("monitor_noise", "real", None, *_NONNEG, "measurement-noise bound nu (A, >= 0)",
          _MON),
    Field("monitor_rms", "real", None, *_NONNEG, "calibration RMS (A, >= 0; 0: no bias rule)",
          _MON),
    Field("monitor_bias_factor", "real", None, *_NONNEG,
          "the bias rule's factor on monitor_rms (>= 0)", _MON),
    Field("monitor_drift_windows", "int", None, *_POS_INT,
          "the drift rule's averaging of the signed residual, in monitor windows (>= 1)", _MON),
    Field("monitor_drift_level", "real", None, *_NONNEG,
          "the drift rule's level without noise (A, >= 0): DRIFT_MARGIN times the card's "
          "calibrated drift_max, else monitor_bias_factor * monitor_rms", _MON),
    Field("speed_tolerance", "real", None, *_NONNEG,
          "the measured speed's declared error (rad/s electrical, >= 0; each residual is "
          "shortened by what a speed off by it explains; 0: none)", _MON),
    Field("monitor_region", "int", None, *_FLAG,
          "1: check y and w against the data-covered box below", _MON),
    Field("region_x_low", "real", "NX", "isfinite(v)", "each finite",
          "the data-covered box of y: low", _MON),
    Field("region_x_high", "real", "NX", "isfinite(v) && (!s->monitor_region || v >= "
          "s->region_x_low[i])", "each finite, >= region_x_low's with monitor_region",
          "and high", _MON),
    Field("region_w_low", "real", "NE", "isfinite(v)", "each finite",
          "the data-covered box of w: low", _MON),
    Field("region_w_high", "real", "NE", "isfinite(v) && (!s->monitor_region || v >= "
          "s->region_w_low[i])", "each finite, >= region_w_low's with monitor_region",
          "and high", _MON),
    Field("tube_margin0", "real", "N", *_NONNEG[:1], "each a finite number >= 0",
          "the tube's margin c_k at w = 0 (A, >= 0)", _MON),
    Field("tube_margin_w", "real", "N", *_NONNEG[:1], "each a finite number >= 0",
          "and its growth per unit of w_k / w (A, >= 0): c_k = c0_k + (w_k / w) cw_k "
          "(current_tightening's c_k at 1)", _MON),
    Field("monitor_reaction", "int", None, "v >= 0 && v <= 2", "0, 1 or 2",
          "while outside the envelope: 0 none (a verdict only), 1 derate (the current limit "
          "lowered by (1 - g) I_MAX, g the sensor gain the residual implies, the largest since "
          "the flag held until every statistic is below 0.5 of its threshold, at most 90 % of "
          "the last stage's limit), 2 safe "
          "(zero current reference from the first flag, held until icndm_rti_reset); "
          "icndm_mpc.control.monitor's REACTIONS", _MON),
)

#: The return code of the first field; field ``k`` (0-based) has ``FIRST_CODE - k``.
FIRST_CODE = -100
_BY_NAME = {f.name: k for k, f in enumerate(FIELDS)}


def code(name: str) -> int:
    """``icndm_rti_init``'s return code for a bad ``name``."""
    if name not in _BY_NAME:
        raise ConfigError(f"icndm_rti_settings: expected one of {sorted(_BY_NAME)}, got "
                          f"{name!r}")
    return FIRST_CODE - _BY_NAME[name]


def field_of_code(rc: int) -> Field | None:
    """The field whose code ``rc`` is (``None``: not a setting's code)."""
    k = FIRST_CODE - int(rc)
    return FIELDS[k] if 0 <= k < len(FIELDS) else None


def _length(f: Field, sizes: Mapping[str, int]) -> int | None:
    return None if f.size is None else int(sizes[f.size])


def ctypes_fields(nx: int, ne: int, horizon: int) -> list[tuple[str, Any]]:
    """The ctypes ``_fields_`` of ``icndm_rti_settings`` for these sizes (double reals: the
    library ctypes loads is the double build)."""
    sizes = {"NX": nx, "NE": ne, "N": horizon}
    out = []
    for f in FIELDS:
        t = ctypes.c_int if f.kind == "int" else ctypes.c_double
        n = _length(f, sizes)
        out.append((f.name, t if n is None else t * n))
    return out


def _comment(text: str, indent: int) -> str:
    lines = textwrap.wrap(text, 96 - indent - 6) or [""]
    pad = " " * (indent + 3)
    return "/* " + f"\n{pad}".join(lines) + " */"


def c_struct() -> str:
    """The ``typedef struct {...} icndm_rti_settings;`` of ``icndm_rti.h``."""
    rows = []
    for f in FIELDS:
        t = "int" if f.kind == "int" else "icndm_rti_real"
        decl = f"    {t} {f.name}{'' if f.size is None else f'[ICNDM_RTI_{f.size}]'};"
        rows.append(f"    {_comment(f.doc, 4)}\n{decl}")
    return ("/* Settings that can change without regenerating the code (generated from\n"
            " * icndm_mpc.control.compiled.settings_table; icndm_rti_init checks each field and\n"
            " * returns its own ICNDM_RTI_BAD_SETTING_<NAME> for a bad one). */\n"
            "typedef struct {\n" + "\n".join(rows) + "\n} icndm_rti_settings;")


def c_codes() -> str:
    """The ``#define ICNDM_RTI_BAD_SETTING_<NAME> (code)`` lines of ``icndm_rti.h``."""
    return "\n".join(f"#define ICNDM_RTI_BAD_SETTING_{f.name.upper()} ({code(f.name)})"
                     for f in FIELDS)


def _check(f: Field) -> str:
    bad = f"return ICNDM_RTI_BAD_SETTING_{f.name.upper()};"
    if f.size is None:
        body = (f"{{ {'int' if f.kind == 'int' else 'icndm_rti_real'} v = s->{f.name}; "
                f"if (!({f.rule})) {bad} }}")
    else:
        body = (f"for (i = 0; i < ICNDM_RTI_{f.size}; ++i) {{ icndm_rti_real v = s->{f.name}[i]; "
                f"if (!({f.rule})) {bad} }}")
    return f"    if ({f.when}) {body}" if f.when else f"    {body}"


def c_functions() -> str:
    """The C of ``icr_settings_check`` (0 or the first bad field's code) and of
    ``icndm_rti_bad_setting`` (a field's name and rule by its code), for ``icndm_rti_data.c``."""
    checks = "\n".join(_check(f) for f in FIELDS)
    # one char array and offsets, not an array of pointers: pointers to strings need
    # relocations, i.e. writable data in a position-independent build
    texts = [f"{f.name}: expected {f.expect}" for f in FIELDS]
    if not all(t.isascii() and '"' not in t and "\\" not in t for t in texts):
        raise ConfigError(f"settings table: expected plain ASCII rules, got {texts}")
    at = [sum(len(t) + 1 for t in texts[:k]) for k in range(len(texts))]
    names = "\n".join(f'    "{t}\\0"' for t in texts)
    return ("int icr_settings_check(const icndm_rti_settings *s); /* icndm_rti_internal.h */\n"
            "int icr_settings_check(const icndm_rti_settings *s) {\n"
            "    int i;\n" + checks + "\n    (void)i;\n    return 0;\n}\n\n"
            f"static const char icr_setting_text[] =\n{names};\n"
            f"static const unsigned short icr_setting_at[{len(FIELDS)}] = {{"
            f"{', '.join(map(str, at))}}};\n\n"
            "const char *icndm_rti_bad_setting(int code) {\n"
            f"    int k = {FIRST_CODE} - code;\n"
            f"    return k >= 0 && k < {len(FIELDS)} ? icr_setting_text + icr_setting_at[k] : 0;"
            "\n}\n\n"
            f"int icndm_rti_settings_layout(int *out, int n) {{\n"
            f"    const int v[{len(FIELDS)}] = {{\n"
            + ",\n".join(f"        (int)offsetof(icndm_rti_settings, {f.name})"
                         for f in FIELDS)
            + f"}};\n    for (int k = 0; k < n && k < {len(FIELDS)}; ++k) out[k] = v[k];\n"
            f"    return {len(FIELDS)};\n}}\n")


def _c_number(v: Any) -> str:
    if isinstance(v, bool | int):
        return str(int(v))
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(f"icndm_rti_defaults: expected finite numbers, got {x}")
    return f"{x:.17g}"


def _checked(values: Mapping[str, Any], sizes: Mapping[str, int]) -> None:
    names = [f.name for f in FIELDS]
    missing = [n for n in names if n not in values]
    extra = [n for n in values if n not in _BY_NAME]
    if missing or extra:
        raise ConfigError(f"icndm_rti_settings: expected a value for every field, got "
                          f"missing {missing}, unknown {extra}")
    for f in FIELDS:
        n = _length(f, sizes)
        got = values[f.name]
        if (n is None) != (not isinstance(got, tuple | list)) or (
                n is not None and len(got) != n):
            raise ConfigError(f"icndm_rti_settings.{f.name}: expected "
                              f"{'a scalar' if n is None else f'{n} values'}, got {got!r}")


def c_defaults(values: Mapping[str, Any], nx: int, ne: int, horizon: int) -> str:
    """The initializer of ``icndm_rti_defaults`` (designated, by name) from values by
    field name (:func:`~icndm_mpc.control.compiled.build.c_settings`)."""
    sizes = {"NX": nx, "NE": ne, "N": horizon}
    _checked(values, sizes)
    items = []
    for f in FIELDS:
        v = values[f.name]
        text = (_c_number(v) if f.size is None
                else "{" + ", ".join(_c_number(x) for x in v) + "}")
        items.append(f"    .{f.name} = {text}")
    return "{\n" + ",\n".join(items) + "\n}"


def pack(values: Mapping[str, Any], nx: int, ne: int, horizon: int,
         struct_type: type[ctypes.Structure]) -> ctypes.Structure:
    """An ``icndm_rti_settings`` (``struct_type``, :func:`~icndm_mpc.control.compiled.abi.
    CSettings` of these sizes) holding ``values`` by field name."""
    sizes = {"NX": nx, "NE": ne, "N": horizon}
    _checked(values, sizes)
    out = struct_type()
    for name, t in struct_type._fields_:
        v = values[name]
        setattr(out, name, t(*v) if isinstance(v, tuple | list) else v)
    return out


def flat_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with each array's elements as ``name[k]`` (an FMU's parameter names)."""
    out: dict[str, Any] = {}
    for f in FIELDS:
        v = values[f.name]
        if isinstance(v, tuple | list):
            out.update({f"{f.name}[{k}]": x for k, x in enumerate(v)})
        else:
            out[f.name] = v
    return out


def refusal(rc: int, values: Mapping[str, Any] | None = None) -> str:
    """The words of an ``icndm_rti_init`` refusal ``rc``: the field, what it expects and
    (``values`` given) what it got."""
    f = field_of_code(rc)
    if f is None:
        return f"icndm_rti_init returned {rc}"
    got = "" if values is None else f", got {values.get(f.name)!r}"
    return f"{f.name}: expected {f.expect}{got}"
