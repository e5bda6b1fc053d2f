"""One viser cost the app removes (issue 15): the type hints of a handle's props, once per class.

viser 1.1.1 (pinned in pyproject.toml) evaluates `typing.get_type_hints` of a handle's props class
for every new scene node or GUI handle (`AssignablePropsBase._prop_hints`, a per-instance cached
property); its modules use string annotations, so each evaluation compiles them again. A plan
makes ~60 nodes (candidate curves, knobs, labels, 32 frustums), and this was a third of drawing
them (~0.6 ms a node on this 2-core machine). The hints depend on the props class alone and viser
only reads them, so `cache_prop_hints` makes the property look them up in one dictionary per
class. `tests/test_app_latency.py` checks the cached hints equal viser's own for every handle kind
the app creates.
"""

from __future__ import annotations

import functools
import threading
from typing import Any, get_type_hints

_HINTS: dict[type, dict[str, Any]] = {}
_LOCK = threading.Lock()


def prop_hints(props_cls: type) -> dict[str, Any]:
    """`typing.get_type_hints(props_cls)`, evaluated once per class (read-only: shared by all handles)."""
    hints = _HINTS.get(props_cls)
    if hints is None:
        with _LOCK:
            hints = _HINTS.setdefault(props_cls, get_type_hints(props_cls))
    return hints


def cache_prop_hints() -> bool:
    """Make viser's handles share `prop_hints` per props class; idempotent. False (nothing changed)
    when this viser has no `AssignablePropsBase._prop_hints` to replace."""
    try:
        from viser import _assignable_props_api as api
    except ImportError:
        return False
    base = getattr(api, "AssignablePropsBase", None)
    current = getattr(base, "__dict__", {}).get("_prop_hints")
    if not isinstance(current, functools.cached_property):
        return False
    if getattr(current.func, "_navwm_cached", False):
        return True

    def _prop_hints(self) -> dict[str, Any]:
        return prop_hints(type(self._impl.props))

    _prop_hints._navwm_cached = True
    prop = functools.cached_property(_prop_hints)
    prop.__set_name__(base, "_prop_hints")
    base._prop_hints = prop
    return True
