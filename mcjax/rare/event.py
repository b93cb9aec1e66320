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
from collections.abc import Iterable, Mapping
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


# an expression longer, or nested deeper, than this is refused before it is parsed or
# walked (Python's parser and the recursive checks would otherwise end in a RecursionError)
MAX_CHARS = 10_000
MAX_DEPTH = 200

# the kinds of a value the checker tracks: a column's kind comes from the row's schema
# (a Mapping column -> kind given to parse_event); "any" is a column of unknown kind
NUM, STR, BOOL, ANY = "number", "string", "boolean", "any"
_FOLD = object()  # no constant value


class _Checker:
    """Refuse anything but the allowed forms; every name must be a column; values are
    typed (a string column in arithmetic, a string compared with a number, a constant that
    cannot be computed) and constant parts folded, all before any episode runs."""

    def __init__(self, kinds: dict[str, str], text: str, opt: str):
        self.kinds, self.text, self.opt = kinds, text, opt

    def fail(self, why: str) -> EventError:
        return EventError(f"{self.opt} {self.text!r}: {why}")

    def what(self, node: ast.AST) -> str:
        return ast.unparse(node)[:60]

    def number(self, node: ast.AST, kind: str, use: str) -> None:
        if kind == STR:
            raise self.fail(f"{self.what(node)!r} is a string: {use} needs numbers")

    def check(self, node: ast.AST) -> tuple[str, object]:
        """(kind, constant value or _FOLD) of ``node``."""
        if isinstance(node, ast.Expression):
            return self.check(node.body)
        if isinstance(node, ast.BoolOp):
            for v in node.values:
                k, _ = self.check(v)
                if k == STR:
                    raise self.fail(f"{self.what(v)!r} is a string, not a condition "
                                    "(compare it, e.g. failure_cause == \"collision_sv\")")
            return BOOL, _FOLD
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub, ast.UAdd)):
            k, c = self.check(node.operand)
            if isinstance(node.op, ast.Not):
                if k == STR:
                    raise self.fail(f"{self.what(node.operand)!r} is a string, not a condition")
                return BOOL, _FOLD
            self.number(node.operand, k, "a sign")
            if c is not _FOLD:
                return NUM, (-c if isinstance(node.op, ast.USub) else +c)
            return NUM, _FOLD
        if isinstance(node, ast.BinOp) and type(node.op) in _BIN:
            (kl, cl), (kr, cr) = self.check(node.left), self.check(node.right)
            self.number(node.left, kl, "arithmetic")
            self.number(node.right, kr, "arithmetic")
            if isinstance(node.op, ast.Div) and cr is not _FOLD and cr == 0:
                raise self.fail(f"{self.what(node)!r} divides by {self.what(node.right)!r}, "
                                "which is 0")
            if cl is not _FOLD and cr is not _FOLD:
                v = _BIN[type(node.op)](cl, cr)
                if not np.isfinite(float(v)):
                    raise self.fail(f"the constant {self.what(node)!r} is not a finite number")
                return NUM, v
            return NUM, _FOLD
        if isinstance(node, ast.Compare):
            kl, _ = self.check(node.left)
            left = node.left
            for op, right in zip(node.ops, node.comparators, strict=True):
                if isinstance(op, (ast.In, ast.NotIn)):
                    if not (isinstance(right, (ast.Tuple, ast.List)) and all(
                            isinstance(e, ast.Constant) for e in right.elts)):
                        raise self.fail("'in' needs a list of constants, e.g. x in (\"a\", "
                                        "\"b\")")
                    for e in right.elts:
                        self.comparable(left, kl, e, self.check(e)[0])
                    continue
                if type(op) not in _CMP:
                    raise self.fail(f"comparison {type(op).__name__} is not allowed")
                kr, _ = self.check(right)
                self.comparable(left, kl, right, kr)
                if kl == STR and kr == STR and type(op) not in (ast.Eq, ast.NotEq):
                    raise self.fail(f"{self.what(left)} {_SYM[type(op)]} "
                                    f"{self.what(right)} orders strings: compare them with "
                                    "== or != (or 'in')")
                left, kl = right, kr
            return BOOL, _FOLD
        if isinstance(node, ast.Call):
            f = node.func.id if isinstance(node.func, ast.Name) else None
            ok = not node.keywords and (f == "abs" and len(node.args) == 1 or
                                        f in ("min", "max") and len(node.args) >= 2)
            if not ok:
                raise self.fail("the only calls allowed are abs(x), min(x, y, ...) and "
                                "max(x, y, ...)")
            for a in node.args:
                self.number(a, self.check(a)[0], f"{f}()")
            return NUM, _FOLD
        if isinstance(node, ast.Name):
            if node.id in ("True", "False"):
                return BOOL, node.id == "True"
            if node.id not in self.kinds:
                near = sorted(c for c in self.kinds
                              if c.split("_")[0] == node.id.split("_")[0])[:8]
                raise self.fail(f"{node.id!r} is not a column of an episode's row"
                                + (f" (similar: {', '.join(near)})" if near else ""))
            return self.kinds[node.id], _FOLD
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool):
                return BOOL, v
            if isinstance(v, (int, float)):
                return NUM, v
            if isinstance(v, str):
                return STR, _FOLD
            raise self.fail(f"constant {v!r} is not allowed")
        raise self.fail(f"{type(node).__name__} is not allowed (columns, constants, "
                        "comparisons, and/or/not, + - * /, abs)")

    def comparable(self, a: ast.AST, ka: str, b: ast.AST, kb: str) -> None:
        if {ka, kb} == {STR, NUM}:
            s, x = (a, b) if ka == STR else (b, a)
            raise self.fail(f"{self.what(s)!r} is a string and {self.what(x)!r} a number: "
                            "they never compare equal or in order")


_SYM = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">="}


def _depth(tree: ast.AST) -> int:
    """The nesting depth of ``tree``, walked without recursion."""
    deepest, stack = 0, [(tree, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        stack.extend((c, d + 1) for c in ast.iter_child_nodes(node))
    return deepest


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


def parse_event(text: str, columns: Iterable[str] | Mapping[str, str],
                opt: str = "--event") -> Event:
    """Check ``text`` against the row's ``columns`` (names, or a mapping name -> kind:
    "number", "string", "boolean" or "any", which types the expression too);
    :class:`EventError` (one line) if it cannot be evaluated."""
    if not isinstance(text, str) or not text.strip():
        raise EventError(f"{opt} {text!r}: an expression over the row's columns is required "
                         "(e.g. failure_cause == \"collision_sv\")")
    if len(text) > MAX_CHARS:
        raise EventError(f"{opt} {text[:40]!r}...: {len(text)} characters, more than "
                         f"{MAX_CHARS} (use min(...)/max(...) of fewer terms, or a metric)")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise EventError(f"{opt} {text!r}: not an expression ({e.msg})") from None
    except (RecursionError, MemoryError):
        tree = None
    if tree is None or _depth(tree) > MAX_DEPTH:
        raise EventError(f"{opt} {text[:40]!r}...: nested more than {MAX_DEPTH} deep (write "
                         "a flatter expression, e.g. min(a, b, c) instead of a chain)")
    kinds = (dict(columns) if isinstance(columns, Mapping) else dict.fromkeys(columns, ANY))
    _Checker(kinds, text, opt).check(tree)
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


def parse_score(text: str, columns: Iterable[str] | Mapping[str, str], threshold: float,
                direction: str, opt: str = "--score") -> Score:
    """A checked score expression (:class:`EventError` if it cannot be evaluated, or is a
    string)."""
    e = parse_event(text, columns, opt)
    kinds = (dict(columns) if isinstance(columns, Mapping) else dict.fromkeys(columns, ANY))
    if _Checker(kinds, text, opt).check(e.tree)[0] == STR:
        raise EventError(f"{opt} {text!r}: is a string; a score is a number (e.g. min_d_sv0)")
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
