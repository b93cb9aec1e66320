"""Failure events and scores as expressions over an episode's row (``mcjax estimate``).

An event is a boolean expression over the columns of one episode's row, in Python syntax
restricted to what a condition needs: column names, numbers, strings, True/False,
comparisons (``< <= > >= == !=``, ``in`` / ``not in`` a list or tuple of constants,
chains like ``0 < min_d_sv0 < 0.5``), ``and`` / ``or`` / ``not``, arithmetic
(``+ - * /``) and ``abs(x)``, ``min(x, y, ...)``, ``max(x, y, ...)`` (per row; NaN, an
undefined value, is skipped by min and max). Nothing else is evaluated (no attribute
access, no other call): an expression is data, not code. Examples::

    failure_cause == "collision_sv"
    min_d_sv0 < 0.5 or min_d_sv1 < 0.5
    failure_cause in ("collision_sv", "lane_end")

:func:`parse_event` checks an expression once, against the columns a row will have, with a
one-line error naming the problem; :meth:`Event.evaluate` gives the event of a DataFrame's
rows. A score (:func:`parse_score`) is a numeric expression of the same kind, e.g.
``min(min_d_sv0, min_d_sv1)``; :func:`score_of` infers it when the event is one comparison
of an expression with a number (``min_d_sv0 < 0.5``: the score is ``min_d_sv0``, lower is
closer to failure, the threshold 0.5).
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mcjax.config import ConfigError

__all__ = ["Event", "EventError", "parse_event", "Score", "parse_score", "score_of"]


class EventError(ConfigError):
    """An event or score expression that cannot be evaluated (one line)."""


_CMP = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
        ast.Eq: operator.eq, ast.NotEq: operator.ne}
_BIN = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
        ast.Div: operator.truediv}


def _check(node: ast.AST, columns: frozenset[str], text: str, opt: str) -> None:
    """Refuse anything but the allowed forms; every name must be a column."""
    if isinstance(node, ast.Expression):
        return _check(node.body, columns, text, opt)
    if isinstance(node, ast.BoolOp):
        for v in node.values:
            _check(v, columns, text, opt)
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub, ast.UAdd)):
        _check(node.operand, columns, text, opt)
    elif isinstance(node, ast.BinOp) and type(node.op) in _BIN:
        _check(node.left, columns, text, opt)
        _check(node.right, columns, text, opt)
    elif isinstance(node, ast.Compare):
        _check(node.left, columns, text, opt)
        for op, right in zip(node.ops, node.comparators, strict=True):
            if isinstance(op, (ast.In, ast.NotIn)):
                if not (isinstance(right, (ast.Tuple, ast.List)) and all(
                        isinstance(e, ast.Constant) for e in right.elts)):
                    raise EventError(f"{opt} {text!r}: 'in' needs a list of constants, "
                                     f"e.g. x in (\"a\", \"b\")")
            elif type(op) not in _CMP:
                raise EventError(f"{opt} {text!r}: comparison {type(op).__name__} is not "
                                 "allowed")
            else:
                _check(right, columns, text, opt)
    elif isinstance(node, ast.Call):
        f = node.func.id if isinstance(node.func, ast.Name) else None
        ok = not node.keywords and (f == "abs" and len(node.args) == 1 or
                                    f in ("min", "max") and len(node.args) >= 2)
        if not ok:
            raise EventError(f"{opt} {text!r}: the only calls allowed are abs(x), "
                             "min(x, y, ...) and max(x, y, ...)")
        for a in node.args:
            _check(a, columns, text, opt)
    elif isinstance(node, ast.Name):
        if node.id not in columns and node.id not in ("True", "False"):
            near = sorted(c for c in columns if c.split("_")[0] == node.id.split("_")[0])[:8]
            raise EventError(f"{opt} {text!r}: {node.id!r} is not a column of an episode's "
                             f"row" + (f" (similar: {', '.join(near)})" if near else ""))
    elif isinstance(node, ast.Constant):
        if not isinstance(node.value, (int, float, str, bool)):
            raise EventError(f"{opt} {text!r}: constant {node.value!r} is not allowed")
    else:
        raise EventError(f"{opt} {text!r}: {type(node).__name__} is not allowed (columns, "
                         "constants, comparisons, and/or/not, + - * /, abs)")


def _eval(node: ast.AST, df: pd.DataFrame):
    if isinstance(node, ast.Expression):
        return _eval(node.body, df)
    if isinstance(node, ast.BoolOp):
        vals = [np.asarray(_eval(v, df), bool) for v in node.values]
        f = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
        out = vals[0]
        for v in vals[1:]:
            out = f(out, v)
        return out
    if isinstance(node, ast.UnaryOp):
        v = _eval(node.operand, df)
        if isinstance(node.op, ast.Not):
            return ~np.asarray(v, bool)
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.BinOp):
        return _BIN[type(node.op)](_eval(node.left, df), _eval(node.right, df))
    if isinstance(node, ast.Compare):
        left = _eval(node.left, df)
        out = np.ones(len(df), bool)
        for op, right in zip(node.ops, node.comparators, strict=True):
            if isinstance(op, (ast.In, ast.NotIn)):
                vals = [e.value for e in right.elts]
                hit = np.asarray(pd.Series(np.asarray(left, object)).isin(vals), bool)
                out &= hit if isinstance(op, ast.In) else ~hit
                continue
            r = _eval(right, df)
            with np.errstate(invalid="ignore"):
                out &= np.asarray(_CMP[type(op)](left, r), bool)  # NaN compares False
            left = r
        return out
    if isinstance(node, ast.Call):
        args = [np.asarray(_eval(a, df), float) for a in node.args]
        if node.func.id == "abs":
            return np.abs(args[0])
        f = np.fmin if node.func.id == "min" else np.fmax  # NaN (undefined) is skipped
        out = args[0]
        for a in args[1:]:
            out = f(out, a)
        return out
    if isinstance(node, ast.Name):
        if node.id in ("True", "False"):
            return node.id == "True"
        return df[node.id].to_numpy()
    return node.value


@dataclass(frozen=True)
class Event:
    """A checked event expression."""

    text: str
    tree: ast.Expression

    def evaluate(self, df: pd.DataFrame) -> np.ndarray:
        """b[n]: the event for each row (a comparison with NaN is False)."""
        v = _eval(self.tree, df)
        out = np.broadcast_to(np.asarray(v, bool), (len(df),))
        return np.array(out)

    def names(self) -> set[str]:
        return {n.id for n in ast.walk(self.tree) if isinstance(n, ast.Name)} - {"True", "False",
                                                                               "abs"}


def parse_event(text: str, columns: Iterable[str], opt: str = "--event") -> Event:
    """Check ``text`` against the row's ``columns``; :class:`EventError` (one line) if it
    cannot be evaluated."""
    if not isinstance(text, str) or not text.strip():
        raise EventError(f"{opt} {text!r}: an expression over the row's columns is required "
                         "(e.g. failure_cause == \"collision_sv\")")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise EventError(f"{opt} {text!r}: not an expression ({e.msg})") from None
    _check(tree, frozenset(columns) | {"abs"}, text, opt)
    return Event(text.strip(), tree)


@dataclass(frozen=True)
class Score:
    """The continuous score that guides the adaptation: a numeric expression of the row,
    failure-like when ``>= threshold`` (direction "above") or ``<= threshold`` ("below")."""

    text: str
    tree: ast.Expression
    threshold: float
    direction: str  # "above" or "below"

    def raw(self, df: pd.DataFrame) -> np.ndarray:
        """f[n]: the expression's value per row (NaN where undefined)."""
        v = _eval(self.tree, df)
        return np.broadcast_to(pd.to_numeric(pd.Series(np.asarray(v).reshape(-1)),
                                             errors="coerce").to_numpy(float)
                               if np.ndim(v) else np.asarray(float(v)), (len(df),)).copy()

    def values(self, df: pd.DataFrame) -> np.ndarray:
        """f[n] oriented so that larger is closer to failure (NaN where undefined, e.g. a
        gap to an SV never beside the EV)."""
        v = self.raw(df)
        return v if self.direction == "above" else -v

    @property
    def oriented_threshold(self) -> float:
        return self.threshold if self.direction == "above" else -self.threshold

    def to_dict(self) -> dict:
        return {"score": self.text, "threshold": self.threshold, "direction": self.direction}


def parse_score(text: str, columns: Iterable[str], threshold: float, direction: str,
                opt: str = "--score") -> Score:
    """A checked score expression (:class:`EventError` if it cannot be evaluated)."""
    e = parse_event(text, columns, opt)
    return Score(e.text, e.tree, float(threshold), direction)


_BELOW = (ast.Lt, ast.LtE)
_ABOVE = (ast.Gt, ast.GtE)


def score_of(event: Event) -> Score | None:
    """The score of an event that is one comparison ``expression op number`` (or ``number op
    expression``) with op one of < <= > >=, else None."""
    b = event.tree.body
    if not (isinstance(b, ast.Compare) and len(b.ops) == 1):
        return None
    left, op, right = b.left, b.ops[0], b.comparators[0]

    def num(n):
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, ast.USub):
            v = num(n.operand)
            return None if v is None else -v
        if isinstance(n, ast.Constant) and isinstance(n.value, (int, float)) and \
                not isinstance(n.value, bool):
            return float(n.value)
        return None

    if num(right) is not None and num(left) is None:
        expr, x, o = left, num(right), op
    elif num(left) is not None and num(right) is None:
        expr, x = right, num(left)
        o = {ast.Lt: ast.Gt(), ast.LtE: ast.GtE(), ast.Gt: ast.Lt(), ast.GtE: ast.LtE()
             }.get(type(op), op)
    else:
        return None
    if not isinstance(o, _BELOW + _ABOVE):
        return None
    text = ast.unparse(expr)
    return Score(text, ast.Expression(body=expr), x, "below" if isinstance(o, _BELOW)
                 else "above")
