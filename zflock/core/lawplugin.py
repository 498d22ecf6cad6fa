"""Control laws from outside zflock: ``law.kind = "package.module:Name"``, or a name
registered under the entry-point group ``zflock.laws``.

A plugged-in law is a class with the shape of the built-in laws (``agent.law.FollowerLaw``):
an initial state from the follower's parameters, and one step from the follower's
``Measurement`` alone.  It declares what the scenario gives it:

    class MyLaw(FollowerLaw):
        Parameters = MyParameters          # a dataclass: the [law] table's own fields
        reads = ("theta_hat0",)            # which shared follower fields it reads, of
                                           # SHARED_FIELDS (Gamma, theta_hat0, v0_m_s)
        def initial_state(self): ...       # self.params: agent.law.AgentParams;
        def step(self, state, meas): ...   # self.params.law.params: a MyParameters

``Parameters``' fields are validated from ``[law]`` like every other field: by their
annotation (``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]``), their default
(a field without one is required), and ``metadata`` bounds (``{"min": 0}`` for >= 0,
``{"positive": True}`` for > 0, ``{"choices": ("a", "b")}``; ``{"doc": "..."}`` says what the
field is).  A field the law does not declare — a built-in law's ``law.alpha`` as much as a
typo — fails naming its dotted path, and so does a shared field not in ``reads``
(zflock/core/scenario.py ``_check_law_fields``, the mechanism the built-in laws use).  A
``__post_init__`` of ``Parameters`` may check more and raise ``ValueError``.

The law's code is not part of the scenario's digest: the digest covers its name and
parameters, not the module's source.
"""
from __future__ import annotations

import dataclasses
import importlib
import typing
from dataclasses import dataclass
from typing import Any
from zflock.errors import UsageError

BUILTIN_LAWS = ("A", "B", "C")
ENTRY_POINT_GROUP = "zflock.laws"
SHARED_FIELDS = {
    "Gamma": "the adaptation gain Γ_i of laws A, B and C",
    "theta_hat0": "the initial parameter estimate θ̂_i(0)",
    "v0_m_s": "the initial leader-velocity estimate v_i(0)",
}
"""Follower fields every built-in law reads and a plugged-in law reads only if it says so
(``reads``)."""


class LawPluginError(UsageError):
    """``law.kind`` names no usable law; the message says why (the scenario loader turns
    it into a ``ScenarioError`` on ``law.kind``)."""


@dataclass(frozen=True)
class LawPlugin:
    """A resolved plugged-in law: the class, where it came from (``module:Name``) and
    what it declares."""

    kind: str  # as the scenario names it
    target: str  # "module:Name" of the class
    cls: type
    parameters: type | None  # a dataclass, or None: the law has no parameters
    reads: frozenset

    @property
    def fields(self) -> tuple:
        return dataclasses.fields(self.parameters) if self.parameters is not None else ()


def _entry_point(name: str):
    from importlib.metadata import entry_points

    matches = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    return matches[0] if matches else None


def registered_laws() -> list[str]:
    """The names registered under the entry-point group ``zflock.laws``."""
    from importlib.metadata import entry_points

    return sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)})


def _load_target(target: str) -> object:
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise LawPluginError(f"must be 'package.module:Name' (got {target!r})")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise LawPluginError(f"cannot import module {module_name!r}: {exc}") from None
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise LawPluginError(f"module {module_name!r} has no {attr!r}") from None
    return obj


_cache: dict[str, LawPlugin] = {}


def resolve_law(kind: str) -> LawPlugin:
    """The plugged-in law ``kind`` names ("package.module:Name" or an entry point's name),
    checked for the declarations above; ``LawPluginError`` says what is wrong."""
    if kind in _cache:
        return _cache[kind]
    if ":" in kind:
        target = kind
        cls = _load_target(kind)
    else:
        ep = _entry_point(kind)
        if ep is None:
            known = registered_laws()
            raise LawPluginError(
                "not a law: the built-in laws are 'A', 'B' and 'C'; a plugged-in law is 'package.module:Name' "
                f"or a name registered under the entry-point group '{ENTRY_POINT_GROUP}' "
                f"({'registered: ' + ', '.join(known) if known else 'none is registered'})")
        target = ep.value
        try:
            cls = ep.load()
        except Exception as exc:  # noqa: BLE001 - whatever the plugin's import raises
            raise LawPluginError(f"the entry point {ep.name} = {ep.value!r} cannot be loaded: "
                                 f"{type(exc).__name__}: {exc}") from None
    if not isinstance(cls, type):
        raise LawPluginError(f"{target} is not a class")
    for method in ("initial_state", "step"):
        if not callable(getattr(cls, method, None)):
            raise LawPluginError(f"{target} has no {method}() (a law is an agent.law.FollowerLaw)")
    params = getattr(cls, "Parameters", None)
    if params is not None and not (isinstance(params, type) and dataclasses.is_dataclass(params)):
        raise LawPluginError(f"{target}.Parameters must be a dataclass (its fields are the [law] table's)")
    reads = frozenset(getattr(cls, "reads", ()))
    unknown = sorted(reads - set(SHARED_FIELDS))
    if unknown:
        raise LawPluginError(f"{target}.reads names {unknown[0]!r}, not a shared follower field "
                             f"({', '.join(SHARED_FIELDS)})")
    plugin = LawPlugin(kind=kind, target=target, cls=cls, parameters=params, reads=reads)
    for f in plugin.fields:
        if f.name == "kind":
            raise LawPluginError(f"{target}.Parameters may not have a field 'kind' (law.kind names the law)")
        _kind_of(f, target)
    _cache[kind] = plugin
    return plugin


# ----------------------------------------------------------------------------- parameters


def _kind_of(f: dataclasses.Field, target: str) -> tuple[str, Any]:
    """("float" | "int" | "bool" | "str" | "vector", element) of a parameter field."""
    tp = f.type
    if isinstance(tp, str):  # from __future__ import annotations
        try:
            tp = eval(tp, {"tuple": tuple, "float": float, "int": int, "bool": bool, "str": str,
                           "typing": typing, **vars(typing)})
        except Exception:  # noqa: BLE001
            raise LawPluginError(f"{target}.Parameters.{f.name}: annotation {f.type!r} is not float, int, bool, "
                                 "str or tuple[float, ...]") from None
    if tp in (float, int, bool, str):
        return tp.__name__, None
    if typing.get_origin(tp) is tuple and typing.get_args(tp) in ((float, ...),):
        return "vector", float
    raise LawPluginError(f"{target}.Parameters.{f.name}: annotation {f.type!r} is not float, int, bool, str "
                         "or tuple[float, ...]")


def parameter_doc(plugin: LawPlugin) -> dict[str, str]:
    """Each parameter's ``metadata["doc"]`` (or its type), for messages."""
    return {f.name: f.metadata.get("doc", str(f.type)) for f in plugin.fields}


def validate_parameters(plugin: LawPlugin, tab: dict, fail) -> Any:
    """The law's ``Parameters`` from the [law] table ``tab`` (its own keys only; the caller
    has rejected the others).  ``fail(field_path, value, reason)`` raises the loader's
    error."""
    if plugin.parameters is None:
        return None
    values = {}
    for f in plugin.fields:
        path = f"law.{f.name}"
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if f.name not in tab:
            if not has_default:
                fail(path, None, f"is required by law {plugin.kind} ({f.metadata.get('doc', f.type)})")
            continue
        value = tab[f.name]
        kind, _ = _kind_of(f, plugin.target)
        values[f.name] = _check_value(path, value, kind, f.metadata, fail)
    try:
        return plugin.parameters(**values)
    except (TypeError, ValueError) as exc:
        fail("law", {k: tab[k] for k in sorted(tab) if k != "kind"}, f"law {plugin.kind}: {exc}")


def _check_value(path: str, value: Any, kind: str, meta, fail) -> Any:
    import math

    def number(x):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            fail(path, value, "must be a number" if kind != "vector" else "must be a list of numbers")
        if not math.isfinite(float(x)):
            fail(path, value, "must be finite")
        return float(x)

    if kind == "float":
        x = number(value)
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail(path, value, "must be an integer")
        x = int(value)
    elif kind == "bool":
        if not isinstance(value, bool):
            fail(path, value, "must be true or false")
        x = value
    elif kind == "str":
        if not isinstance(value, str):
            fail(path, value, "must be a string")
        x = value
    else:
        if not isinstance(value, (list, tuple)):
            fail(path, value, "must be a list of numbers")
        x = tuple(number(v) for v in value)
    items = x if kind == "vector" else (x,)
    if kind in ("float", "int", "vector"):
        if "min" in meta and any(v < meta["min"] for v in items):
            fail(path, value, f"must be >= {meta['min']}")
        if meta.get("positive") and any(not v > 0 for v in items):
            fail(path, value, "must be > 0")
        if "max" in meta and any(v > meta["max"] for v in items):
            fail(path, value, f"must be <= {meta['max']}")
    if "choices" in meta and x not in meta["choices"]:
        fail(path, value, f"must be one of {', '.join(repr(c) for c in meta['choices'])}")
    return x
