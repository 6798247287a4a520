"""Arithmetic expressions of a task file's state map: ``"arctan2(-obs[1], -obs[0])"``.

An expression may use numbers, the names it is given (``obs``, the observation, indexed by an
integer; or the state's coordinate names), ``pi``, the operators + - * / ** and the functions
sin, cos, tan, arctan2, sqrt, abs, exp, log. Nothing else is evaluated (no attribute, no call
of anything else), so a task file cannot run code.
"""
from __future__ import annotations

import ast
import math

import numpy as np

FUNCTIONS = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "arctan2": np.arctan2, "sqrt": np.sqrt,
             "abs": np.abs, "exp": np.exp, "log": np.log}
OPERATORS = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide, ast.Pow: np.power}


class ExprError(ValueError):
    """An expression that is not of the grammar above, or reads what is not there; one line."""


def compile_expr(text: str):
    """The parsed expression (checked against the grammar); ExprError says what is not allowed."""
    try:
        tree = ast.parse(str(text), mode="eval").body
    except SyntaxError:
        raise ExprError(f"'{text}' is not an expression") from None
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS or node.keywords:
                raise ExprError(f"'{text}': only {', '.join(FUNCTIONS)} may be called")
        elif isinstance(node, ast.BinOp) and type(node.op) not in OPERATORS:
            raise ExprError(f"'{text}': operator {type(node.op).__name__} is not allowed (+ - * / **)")
        elif not isinstance(node, (ast.Expression, ast.BinOp, ast.UnaryOp, ast.USub, ast.UAdd, ast.Constant,
                                   ast.Name, ast.Load, ast.Subscript, ast.Call, ast.operator)):
            raise ExprError(f"'{text}': {type(node).__name__} is not allowed")
        if isinstance(node, ast.Constant) and not isinstance(node.value, (int, float)):
            raise ExprError(f"'{text}': only numbers may be written")
    return tree


def names(tree) -> set[str]:
    """The names an expression reads (its functions and pi not counted)."""
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} - set(FUNCTIONS) - {"pi"}


def evaluate(tree, env: dict) -> float:
    """The expression's value with the names of ``env`` (a name -> number or array)."""
    def ev(n):
        if isinstance(n, ast.Constant):
            return float(n.value)
        if isinstance(n, ast.Name):
            if n.id == "pi":
                return math.pi
            if n.id not in env:
                raise ExprError(f"unknown name '{n.id}' (known: {', '.join(sorted(env))}, pi)")
            return env[n.id]
        if isinstance(n, ast.UnaryOp):
            v = ev(n.operand)
            return -v if isinstance(n.op, ast.USub) else v
        if isinstance(n, ast.BinOp):
            return OPERATORS[type(n.op)](ev(n.left), ev(n.right))
        if isinstance(n, ast.Call):
            return FUNCTIONS[n.func.id](*[ev(a) for a in n.args])
        if isinstance(n, ast.Subscript):
            base, idx = ev(n.value), ev(n.slice)
            if float(idx) != int(idx):
                raise ExprError(f"an index must be a whole number, not {idx}")
            arr = np.ravel(np.asarray(base))
            if not -arr.size <= int(idx) < arr.size:
                raise ExprError(f"index {int(idx)} is outside the {arr.size} entries")
            return arr[int(idx)]
        raise ExprError(f"cannot evaluate {type(n).__name__}")
    return float(ev(tree))
