"""``--where``: a session filter written as a Python comparison over the sessions table's columns.

``task == 'lever' and subject != 's03'``, ``duration_s < 2``, ``task in ('lever', 'faucet')``,
``not success``: names are columns of the ``sessions`` table, values are literals; ``and``, ``or``,
``not``, comparisons (chained too) and ``in`` / ``not in`` over a tuple or list of literals. Parsed with
:mod:`ast` and evaluated by walking the tree: nothing is ever executed, so no call, attribute or
subscript can run (written by hand because pandas' ``query`` evaluates expressions, which a filter of
sessions to delete must not do).
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable, Iterable

_COMPARE = {ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le,
            ast.Gt: operator.gt, ast.GtE: operator.ge,
            ast.In: lambda a, b: a in b, ast.NotIn: lambda a, b: a not in b}


class WhereError(ValueError):
    """A ``--where`` expression that cannot be used; the message is one line saying why."""


def compile_where(text: str, columns: Iterable[str]) -> Callable[[dict], bool]:
    """A predicate over a sessions row (a dict) for the expression ``text``; :class:`WhereError` naming
    the problem (a syntax error, an unknown column with the known ones, a construct that is not allowed)."""
    columns = set(columns)
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise WhereError(f"--where {text!r}: not an expression ({exc.msg}); e.g. \"task == 'lever'\"") from None
    _check(tree.body, text, columns)
    return lambda row: bool(_eval(tree.body, row))


def _check(node: ast.AST, text: str, columns: set[str]) -> None:
    if isinstance(node, ast.BoolOp):
        for v in node.values:
            _check(v, text, columns)
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        _check(node.operand, text, columns)
    elif isinstance(node, ast.Compare):
        if not all(type(op) in _COMPARE for op in node.ops):
            raise WhereError(f"--where {text!r}: only ==, !=, <, <=, >, >=, in and not in compare")
        for v in (node.left, *node.comparators):
            _check(v, text, columns)
    elif isinstance(node, ast.Name):
        if node.id not in columns and node.id not in ("True", "False", "None"):
            raise WhereError(f"--where {text!r}: no sessions column {node.id!r}; columns: {', '.join(sorted(columns))}")
    elif isinstance(node, (ast.Tuple, ast.List)):
        for v in node.elts:
            if not isinstance(v, ast.Constant):
                raise WhereError(f"--where {text!r}: a list holds literals only")
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
        pass
    elif not isinstance(node, ast.Constant):
        raise WhereError(f"--where {text!r}: {type(node).__name__} is not allowed (columns, literals, comparisons, "
                         "and/or/not only)")


def _eval(node: ast.AST, row: dict):
    if isinstance(node, ast.BoolOp):
        values = (_eval(v, row) for v in node.values)
        return all(values) if isinstance(node.op, ast.And) else any(values)
    if isinstance(node, ast.UnaryOp):
        value = _eval(node.operand, row)
        return (not value) if isinstance(node.op, ast.Not) else -value
    if isinstance(node, ast.Compare):
        left = _eval(node.left, row)
        for op, right_node in zip(node.ops, node.comparators):
            right = _eval(right_node, row)
            try:
                ok = _COMPARE[type(op)](left, right)
            except TypeError:  # a null or another type: not a match
                return False
            if not ok:
                return False
            left = right
        return True
    if isinstance(node, ast.Name):
        return {"True": True, "False": False, "None": None}[node.id] if node.id not in row else row[node.id]
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(v.value for v in node.elts)
    return node.value
