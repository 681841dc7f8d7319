"""Load-time row filters over a release: ``where="not idle and success"``.

A predicate is a small expression language parsed with Python's ``ast`` and evaluated column
by column with NumPy (nothing is ``eval``-ed; any other syntax is refused, naming it):

- names: a column of rows.parquet (``idle``, ``split``, ``task``, ``frame_index``,
  ``subtask_index``, ``geometry_valid_subtask``, ...) or, when rows.parquet has none of that
  name, of episodes.parquet (``success``, ``flagged``, ``idle_fraction``, ``frozen_frames``,
  ``max_step_s``, ``replay_drift``, ...), given to each of the episode's rows;
- literals: numbers, strings, ``True``, ``False``, ``None``;
- ``and``, ``or``, ``not``; comparisons ``== != < <= > >=`` (chains too), ``in`` / ``not in`` a
  list or tuple of literals; ``-x``;
- ``flag("frozen")``: the episode carries a qc flag of that name (``frozen:image`` counts for
  ``frozen``; ``flag("frozen:image")`` asks for that view).

Unknown values (a null ``success``: no source knows it) follow SQL: a comparison with an
unknown is unknown, ``not`` unknown is unknown, ``False and`` unknown is False, ``True or``
unknown is True; a row is selected only when the predicate is known to be true. So
``where="success"`` and ``where="not success"`` both leave out episodes of unknown success.
The filter changes what a loader returns, never the release (its manifest and files).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError

FUNCTIONS = ("flag",)


@dataclass(frozen=True)
class Predicate:
    text: str
    tree: ast.Expression
    names: frozenset[str]  # the columns it reads
    flags: bool  # it calls flag(), which reads the qc_flags column

    def columns(self) -> set[str]:
        return set(self.names) | ({"qc_flags"} if self.flags else set())


def parse(text: str) -> Predicate:
    """Check ``text`` and return its parsed form (a ConfigError names what is not allowed)."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"where={text!r}: a filter is a non-empty expression, e.g. \"not idle and success\"")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise ConfigError(f"where={text!r}: not an expression ({e.msg}, column {e.offset})") from None
    names: set[str] = set()
    flags = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            if not (isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS) or node.keywords or len(node.args) != 1 \
                    or not (isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                raise ConfigError(f"where={text!r}: the only call is flag(\"name\"), e.g. flag(\"frozen\")")
            flags = True
        elif isinstance(node, ast.Name):
            if node.id not in FUNCTIONS:
                names.add(node.id)
        elif isinstance(node, ast.Compare):
            for op, right in zip(node.ops, node.comparators):
                if isinstance(op, (ast.In, ast.NotIn)) and not (isinstance(right, (ast.List, ast.Tuple)) and all(isinstance(x, ast.Constant) for x in right.elts)):
                    raise ConfigError(f"where={text!r}: `in` takes a list of literals, e.g. split in [\"train\", \"val\"]")
        elif not isinstance(node, _ALLOWED):
            raise ConfigError(f"where={text!r}: {type(node).__name__} is not allowed in a filter (names, literals, and/or/not, comparisons, in [...], flag(...))")
    return Predicate(text, tree, frozenset(names), flags)


_ALLOWED = (ast.Expression, ast.BoolOp, ast.And, ast.Or, ast.UnaryOp, ast.Not, ast.USub, ast.Compare, ast.Eq, ast.NotEq, ast.Lt, ast.LtE,
            ast.Gt, ast.GtE, ast.In, ast.NotIn, ast.Name, ast.Load, ast.Constant, ast.List, ast.Tuple, ast.Call)


class Value:
    """A column of n values and which of them are known (SQL nulls)."""

    __slots__ = ("v", "known")

    def __init__(self, v: np.ndarray, known: np.ndarray) -> None:
        self.v, self.known = v, known


def evaluate(pred: Predicate, column: Callable[[str], tuple[np.ndarray, np.ndarray]], n: int,
             has_flag: Callable[[str], np.ndarray] | None = None) -> np.ndarray:
    """The rows selected by ``pred`` (bool [n]). ``column(name)`` gives (values [n], known [n]),
    raising KeyError for an unknown name; ``has_flag(name)`` gives bool [n]."""

    def const(x: Any) -> Value:
        if x is None:
            return Value(np.zeros(n), np.zeros(n, bool))
        return Value(np.full(n, x, dtype=object if isinstance(x, str) else None), np.ones(n, bool))

    def truth(x: Value) -> Value:
        v = x.v
        if v.dtype == object:  # strings: non-empty is true (as Python)
            return Value(np.array([bool(s) for s in v], bool), x.known)
        return Value(v.astype(bool), x.known)

    def ev(node: ast.AST) -> Value:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant):
            return const(node.value)
        if isinstance(node, ast.Name):
            try:
                v, k = column(node.id)
            except KeyError as e:
                raise ConfigError(f"where={pred.text!r}: {e.args[0]}") from None
            return Value(v, k)
        if isinstance(node, ast.Call):
            name = node.args[0].value  # type: ignore[attr-defined]
            if has_flag is None:
                raise ConfigError(f"where={pred.text!r}: flag() needs the qc_flags column (a release of layout @3)")
            return Value(has_flag(name), np.ones(n, bool))
        if isinstance(node, ast.UnaryOp):
            x = ev(node.operand)
            if isinstance(node.op, ast.Not):
                t = truth(x)
                return Value(~t.v, t.known)
            return Value(-x.v.astype(np.float64), x.known)
        if isinstance(node, ast.BoolOp):
            vals = [truth(ev(x)) for x in node.values]
            out = vals[0]
            for x in vals[1:]:
                out = _and(out, x) if isinstance(node.op, ast.And) else _or(out, x)
            return out
        if isinstance(node, ast.Compare):
            left = ev(node.left)
            result = Value(np.ones(n, bool), np.ones(n, bool))
            for op, comp in zip(node.ops, node.comparators):
                if isinstance(op, (ast.In, ast.NotIn)):
                    items = [c.value for c in comp.elts]  # type: ignore[attr-defined]
                    if left.v.dtype == object:
                        hit = np.isin(left.v, np.array([i for i in items if isinstance(i, str)], dtype=object))
                    else:
                        hit = np.isin(left.v, [i for i in items if not isinstance(i, str) and i is not None])
                    r = Value(hit if isinstance(op, ast.In) else ~hit, left.known.copy())
                    right = left
                else:
                    right = ev(comp)
                    r = Value(_compare(op, left.v, right.v, pred.text), left.known & right.known)
                result = _and(result, r)
                left = right
            return result
        raise ConfigError(f"where={pred.text!r}: {type(node).__name__} is not allowed")

    out = truth(ev(pred.tree))
    return out.v & out.known


def _and(a: Value, b: Value) -> Value:
    """Kleene and: known when both are, or when either is a known False."""
    known = (a.known & b.known) | (a.known & ~a.v) | (b.known & ~b.v)
    return Value((a.v & a.known) & (b.v & b.known), known)


def _or(a: Value, b: Value) -> Value:
    """Kleene or: known when both are, or when either is a known True."""
    known = (a.known & b.known) | (a.known & a.v) | (b.known & b.v)
    return Value((a.v & a.known) | (b.v & b.known), known)


def _compare(op: ast.cmpop, a: np.ndarray, b: np.ndarray, text: str) -> np.ndarray:
    if (a.dtype == object) != (b.dtype == object):
        if isinstance(op, ast.Eq):
            return np.zeros(len(a), bool)
        if isinstance(op, ast.NotEq):
            return np.ones(len(a), bool)
        raise ConfigError(f"where={text!r}: a text column is compared with a number")
    fn = {ast.Eq: np.equal, ast.NotEq: np.not_equal, ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater, ast.GtE: np.greater_equal}[type(op)]
    if a.dtype == object:
        return np.array([bool(fn(x, y)) for x, y in zip(a, b)], bool)
    return fn(a, b)


def select_rows(pred: Predicate, rows_table: Any, episodes_table: Any) -> np.ndarray:
    """Row positions (sorted int64) of rows.parquet selected by ``pred``; episode columns are
    joined on ``episode_index`` (both tables sorted by it)."""
    import pyarrow as pa

    n = rows_table.num_rows
    ep_rows = rows_table["episode_index"].to_numpy()
    ep_idx = episodes_table["episode_index"].to_numpy() if episodes_table is not None else np.zeros(0, np.int64)
    pos = np.clip(np.searchsorted(ep_idx, ep_rows), 0, max(len(ep_idx) - 1, 0))

    def as_numpy(col) -> tuple[np.ndarray, np.ndarray]:
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
            raise KeyError(f"column {col_name!r} holds lists; compare one of its values in your own code, or use flag() for qc_flags")
        known = col.is_valid().to_numpy(zero_copy_only=False)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            vals = np.array(col.fill_null("").to_pylist(), dtype=object)
        elif pa.types.is_boolean(col.type):
            vals = col.fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        else:
            vals = col.fill_null(0).to_numpy(zero_copy_only=False)
        return vals, known

    col_name = ""

    def column(name: str) -> tuple[np.ndarray, np.ndarray]:
        nonlocal col_name
        col_name = name
        if name in rows_table.column_names:
            return as_numpy(rows_table[name])
        if episodes_table is not None and name in episodes_table.column_names:
            v, k = as_numpy(episodes_table[name])
            if not len(ep_idx):
                return v[:0].repeat(0), np.zeros(n, bool)
            found = ep_idx[pos] == ep_rows
            return v[pos], k[pos] & found
        known = sorted(c for c in rows_table.column_names) + sorted(c for c in (episodes_table.column_names if episodes_table is not None else []) if c not in rows_table.column_names)
        raise KeyError(f"no column {name!r} in rows.parquet or episodes.parquet (columns: {', '.join(known)})")

    def has_flag(name: str) -> np.ndarray:
        if episodes_table is None or "qc_flags" not in episodes_table.column_names:
            raise ConfigError(f"where={pred.text!r}: flag() needs the qc_flags column (a release of layout @3)")
        per_ep = np.array([any(f == name or f.startswith(name + ":") for f in (fl or [])) for fl in episodes_table["qc_flags"].to_pylist()], bool)
        return per_ep[pos] & (ep_idx[pos] == ep_rows) if len(ep_idx) else np.zeros(n, bool)

    mask = evaluate(pred, column, n, has_flag)
    return np.nonzero(mask)[0].astype(np.int64)
