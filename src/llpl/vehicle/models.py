"""CommonRoad's vehicle models, compiled with numba.

We do not rewrite the dynamics: we compile the package's own Python functions. Each function's code object
is rebound to a globals dict whose helpers (steering and acceleration constraints, the Pacejka tyre
formulas, the kinematic centre-of-gravity model) are their compiled versions, then `numba.njit` compiles
it. The result is bit-identical to the Python reference (tests/test_vehicle_models.py checks this), and the
package's Python functions remain the test reference.

Before compiling, each function's source goes through one mechanical, semantics-preserving rewrite of its
syntax tree (`_rewrite`; a function whose source cannot be read, or that defines nested scopes, is
compiled as it is): lists become locals or arrays. numba's typed lists cost an allocation and reflection
on every build and read. A local list built with `name = []` / `list()` / `[a, b]` and `name.append(e)`,
used only in those forms, as `name[i]` or as a plain read (returned, passed on), and never appended to in
a loop, becomes
(a) plain locals `name_0, name_1, ...` when its length is fixed: bound and appended to only by the
    function's top-level statements, read and written only as `name[k]` with a constant k after element
    k exists, and leaving the function only by `return name`, which returns a tuple (the tyre model's
    `res`, the kinematic models' `u` and `f`); or else
(b) a preallocated float64 array with a fill counter `name_n`: appends write `name[name_n]`, `name[i]`
    stays, any other read is the filled slice `name[:name_n]`; the capacity is the longest literal plus
    the number of appends (MB's `u`, `f`, `x_ks`).
The lists of CommonRoad's models hold floats (inputs, derivatives, tyre forces), as numba's list typing
already made them; a tuple returned where the Python returns a list is only indexed by its callers
(anything else would not compile).

Measured on MB, one evaluation (medians, all variants compiled in one process on this shared 2-core
machine): 4.2 us as the package wrote it, 2.85 us with lists as arrays, 2.55 us with fixed lists as locals
too. Computing repeated `math.sin/cos(x[k])` once as well changed nothing measurable: LLVM already merges
the repeated intrinsic calls on the same loaded value, so that rewrite was removed again.

States follow CommonRoad's numbering (see `Model.names`); inputs are u = [steering velocity [rad/s],
longitudinal acceleration [m/s^2]].
"""

from __future__ import annotations

import ast
import inspect
import textwrap
import types
from dataclasses import dataclass

import numba
import numpy as np
import vehiclemodels.utils.acceleration_constraints as _acc
import vehiclemodels.utils.steering_constraints as _steer
import vehiclemodels.utils.tire_model as _tire
import vehiclemodels.utils.vehicle_dynamics_ks_cog as _ks_cog
import vehiclemodels.vehicle_dynamics_ks as _ks
import vehiclemodels.vehicle_dynamics_mb as _mb
import vehiclemodels.vehicle_dynamics_st as _st
import vehiclemodels.vehicle_dynamics_std as _std
from vehiclemodels.init_ks import init_ks
from vehiclemodels.init_mb import init_mb
from vehiclemodels.init_st import init_st
from vehiclemodels.init_std import init_std

# ------------------------------------------------------------------------------------------------ rewriting
_NOT_SIMPLE = (ast.Lambda, ast.ClassDef, ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp,
               ast.FunctionDef, ast.AsyncFunctionDef, ast.Global, ast.Nonlocal)  # fmt: skip


def _parents(fn) -> dict:
    """{id(node): (parent, inside a loop)} for every node below the function definition `fn`."""
    where = {}

    def walk(node, loop):
        for child in ast.iter_child_nodes(node):
            where[id(child)] = (node, loop)
            walk(child, loop or isinstance(child, (ast.For, ast.While)))

    walk(fn, False)
    return where


def _names(tree, name: str) -> list[ast.Name]:
    return [n for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id == name]


def _index(node) -> int | None:
    """k of a constant, non-negative index."""
    ok = isinstance(node, ast.Constant) and type(node.value) is int and node.value >= 0
    return node.value if ok else None


def _call(node, func: str | None = None, nargs: int = 1):
    """The call's function name (`f` or `module.f`) if `node` is a plain call with nargs arguments."""
    if not (isinstance(node, ast.Call) and len(node.args) == nargs and not node.keywords):
        return None
    name = ast.unparse(node.func) if isinstance(node.func, ast.Name | ast.Attribute) else None
    return name if func is None or name == func else None


def _list_capacity(fn, name: str, where: dict) -> int | None:
    """Capacity of an array standing in for the local list `name`; None unless every use is `name = <list>`
    (not reading `name`), `name.append(e)` as a statement outside loops, `name[i]` (no slice) or a read."""
    longest, appends = None, 0
    for node in _names(fn, name):
        parent, loop = where[id(node)]
        if isinstance(node.ctx, ast.Store):
            value = parent.value if isinstance(parent, ast.Assign) and parent.targets == [node] else None
            if not (
                (isinstance(value, ast.List) and not any(isinstance(e, ast.Starred) for e in value.elts))
                or _call(value, "list", 0)
            ) or _names(value, name):
                return None
            longest = max(longest or 0, len(getattr(value, "elts", ())))
        elif isinstance(node.ctx, ast.Del):
            return None
        elif isinstance(parent, ast.Attribute):
            call = where[id(parent)][0]
            if loop or _call(call, f"{name}.append") is None or not isinstance(where[id(call)][0], ast.Expr):
                return None
            appends += 1
        elif isinstance(parent, ast.Subscript) and isinstance(parent.slice, ast.Slice):
            return None
    return None if longest is None else longest + appends


def _scalar_list(fn, name: str, where: dict) -> list | None:
    """The statements creating the elements of a local list `name` that can become plain locals, in order,
    or None. It must be bound once (`name = <list>`) and appended to (`name.append(e)`) only by statements
    of the function's top level, be read or written only as `name[k]` (k constant) after element k exists,
    and leave the function, if at all, by `return name` after its last append."""
    top = {id(stmt): i for i, stmt in enumerate(fn.body)}

    def line(node):  # index of the top-level statement holding node
        while id(node) not in top:
            node = where[id(node)][0]
        return top[id(node)]

    made, uses = [], []  # (statement index, element count after it); (statement index, k or "return")
    for node in _names(fn, name):
        parent = where[id(node)][0]
        grand = where[id(parent)][0] if id(parent) in where else None
        if isinstance(node.ctx, ast.Store):
            if made or id(parent) not in top or _list_capacity(fn, name, where) is None:
                return None
            made.append((top[id(parent)], len(getattr(parent.value, "elts", ()))))
        elif isinstance(parent, ast.Attribute):  # append (checked by _list_capacity)
            if id(grand) not in where or id(where[id(grand)][0]) not in top:
                return None
            made.append((top[id(where[id(grand)][0])], None))
        elif isinstance(parent, ast.Subscript) and parent.value is node and _index(parent.slice) is not None:
            uses.append((line(parent), _index(parent.slice)))
        elif isinstance(parent, ast.Return) and id(parent) in top:
            uses.append((top[id(parent)], "return"))
        else:
            return None
    made.sort()
    if not made or made[0][1] is None:
        return None
    counts, n = [], 0
    for i, size in made:
        n = size if size is not None else n + 1
        counts.append((i, n))
    for i, k in uses:
        before = [c for j, c in counts if j < i]
        if (
            not before
            or (k == "return" and (before[-1] != n or n == 0))
            or (k != "return" and k >= before[-1])
        ):
            return None
    return [i for i, _ in counts]


class _ListsToScalars(ast.NodeTransformer):
    """Rule 1 of the module docstring, first form: `name = [a]; name.append(b)` -> `name_0 = a; name_1 = b`,
    `name[k]` -> `name_k`, `return name` -> `return (name_0, name_1)`."""

    def __init__(self, lists: dict):
        self.lists, self.count = lists, dict.fromkeys(lists, 0)  # name -> {k: local name}

    def visit_Assign(self, node):
        self.generic_visit(node)
        name = node.targets[0].id if isinstance(node.targets[0], ast.Name) else None
        if name not in self.lists:
            return node
        elts = getattr(node.value, "elts", [])
        self.count[name] = len(elts)
        return [_stmt(f"{self.lists[name][k]} = VALUE", VALUE=e) for k, e in enumerate(elts)] or ast.Pass()

    def visit_Expr(self, node):
        owner = getattr(getattr(node.value, "func", None), "value", None)
        if not (isinstance(owner, ast.Name) and owner.id in self.lists):
            return self.generic_visit(node)
        k = self.count[owner.id]
        self.count[owner.id] = k + 1
        return _stmt(f"{self.lists[owner.id][k]} = VALUE", VALUE=self.visit(node.value.args[0]))

    def visit_Subscript(self, node):
        if isinstance(node.value, ast.Name) and node.value.id in self.lists:
            return ast.Name(self.lists[node.value.id][_index(node.slice)], node.ctx)
        return self.generic_visit(node)

    def visit_Return(self, node):
        if isinstance(node.value, ast.Name) and node.value.id in self.lists:
            names = self.lists[node.value.id]
            items = [ast.Name(names[k], ast.Load()) for k in range(self.count[node.value.id])]
            return ast.Return(ast.Tuple(items, ast.Load()))
        return self.generic_visit(node)


def _stmt(text: str, **values) -> ast.stmt:
    """Parse one statement, replacing the names given as keywords by expressions."""
    node = ast.parse(text).body[0]
    for sub in ast.walk(node):
        for field, value in ast.iter_fields(sub):
            if isinstance(value, ast.Name) and value.id in values:
                setattr(sub, field, values[value.id])
    return node


class _ListsToArrays(ast.NodeTransformer):
    """Rewrite 1 of the module docstring for the lists {name: (capacity, counter name)}."""

    def __init__(self, lists: dict, np_name: str):
        self.lists, self.np = lists, np_name

    def visit_Assign(self, node):
        self.generic_visit(node)
        name = node.targets[0].id if isinstance(node.targets[0], ast.Name) else None
        if name not in self.lists:
            return node
        (cap, n), elts = self.lists[name], getattr(node.value, "elts", [])
        out = [_stmt(f"{name} = {self.np}.empty({cap})")]
        out += [_stmt(f"{name}[{i}] = VALUE", VALUE=e) for i, e in enumerate(elts)]
        return [*out, _stmt(f"{n} = {len(elts)}")]

    def visit_Expr(self, node):
        owner = getattr(getattr(node.value, "func", None), "value", None)
        if not (isinstance(owner, ast.Name) and owner.id in self.lists):
            return self.generic_visit(node)
        n = self.lists[owner.id][1]  # the only method call left on these names: append
        return [_stmt(f"{owner.id}[{n}] = VALUE", VALUE=self.visit(node.value.args[0])), _stmt(f"{n} += 1")]

    def visit_Subscript(self, node):
        if isinstance(node.value, ast.Name) and node.value.id in self.lists:
            node.slice = self.visit(node.slice)
            return node
        return self.generic_visit(node)

    def visit_Name(self, node):
        if node.id in self.lists and isinstance(node.ctx, ast.Load):
            counter = ast.Name(self.lists[node.id][1], ast.Load())
            return ast.Subscript(node, ast.Slice(None, counter), ast.Load())
        return node


def _fresh(used: set, name: str) -> str:
    while name in used:
        name = "_" + name
    used.add(name)
    return name


def _rewrite(func, g: dict):
    """`func` rebuilt from its rewritten source in the globals `g` (which gains a numpy name), or None."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(func)))
    except (OSError, TypeError, SyntaxError):
        return None
    fn = tree.body[0]
    if not isinstance(fn, ast.FunctionDef) or fn.decorator_list or func.__closure__:
        return None
    if any(isinstance(n, _NOT_SIMPLE) for n in ast.walk(fn) if n is not fn):
        return None
    ast.increment_lineno(tree, func.__code__.co_firstlineno - 1)
    params = {a.arg for a in ast.walk(fn.args) if isinstance(a, ast.arg)}
    names = {n.id for n in ast.walk(fn) if isinstance(n, ast.Name)}
    used = params | names
    np_name = _fresh(used, "_np")
    where = _parents(fn)
    lists, scalars = {}, {}
    for name in sorted(names - params):
        if (cap := _list_capacity(fn, name, where)) is None:
            continue
        if _scalar_list(fn, name, where) is not None:
            scalars[name] = [_fresh(used, f"{name}_{k}") for k in range(cap)]
        else:
            lists[name] = (cap, _fresh(used, f"{name}_n"))
    _ListsToScalars(scalars).visit(fn)
    _ListsToArrays(lists, np_name).visit(fn)
    ast.fix_missing_locations(tree)
    g[np_name] = np
    namespace: dict = {}
    exec(compile(tree, func.__code__.co_filename, "exec"), g, namespace)
    clone = namespace[fn.name]
    clone.__defaults__ = func.__defaults__
    return clone


def _compile(func, helpers: dict):
    """njit `func`, rewritten (see the module docstring), with the given globals replaced by compiled
    helpers (cached on disk)."""
    g = dict(func.__globals__)
    g.update(helpers)
    clone = _rewrite(func, g)
    if clone is None:
        clone = types.FunctionType(func.__code__, g, func.__name__, func.__defaults__, func.__closure__)
    clone.__module__ = func.__module__
    clone.__qualname__ = func.__qualname__
    return numba.njit(cache=True)(clone)


_sign = numba.njit(cache=True)(_tire.sign)
_tire_jit = types.ModuleType("tire_model_jit")
for _name in ("formula_longitudinal", "formula_lateral", "formula_longitudinal_comb", "formula_lateral_comb"):
    setattr(_tire_jit, _name, _compile(getattr(_tire, _name), {"sign": _sign}))
_constraints = {
    "steering_constraints": numba.njit(cache=True)(_steer.steering_constraints),
    "acceleration_constraints": numba.njit(cache=True)(_acc.acceleration_constraints),
}
_ks_cog_jit = _compile(_ks_cog.vehicle_dynamics_ks_cog, _constraints)
_helpers = {
    **_constraints,
    "vehicle_dynamics_ks_cog": _ks_cog_jit,
    "tireModel": _tire_jit,
    "tire_model": _tire_jit,
}

ks_rhs = _compile(_ks.vehicle_dynamics_ks, _helpers)
st_rhs = _compile(_st.vehicle_dynamics_st, _helpers)
std_rhs = _compile(_std.vehicle_dynamics_std, _helpers)
mb_rhs = _compile(_mb.vehicle_dynamics_mb, _helpers)

KS, ST, STD, MB = 0, 1, 2, 3  # model ids used inside compiled code
# [m/s^2] a horizontal acceleration no tyre on a road gives (they give at most about 1.2 g): a model that
# reports more has left its domain (MB's, for instance, when the car rolls over, which it does not represent)
A_DOMAIN = 2.0 * 9.81


@numba.njit(cache=True)
def rhs(model: int, x, u, p):
    """x_dot = f(x, u, p) for the model id; returns a float64 array like x."""
    if model == KS:
        return np.asarray(ks_rhs(x, u, p))
    if model == ST:
        return np.asarray(st_rhs(x, u, p))
    if model == STD:
        return np.asarray(std_rhs(x, u, p))
    return np.asarray(mb_rhs(x, u, p))


@numba.njit(cache=True)
def outputs(model: int, x, xdot, p, out):
    """Write the quantities sensors and metrics need into `out` (9,).

    out = [X, Y, yaw, v_x, v_y, yaw_rate, a_x, a_y, delta]: position of the centre of gravity [m],
    yaw [rad], body-frame velocity [m/s], yaw rate [rad/s], body-frame acceleration [m/s^2] (what an IMU
    at the reference point measures, gravity excluded), front-wheel steering angle [rad].
    """
    out[0] = x[0]
    out[1] = x[1]
    out[2] = x[4]
    out[8] = x[2]
    if model == KS:  # KS's reference point is the rear axle: report the centre of gravity like the others
        # (a rigid body without slip: the CoG, b ahead of the rear axle, moves at (v, b r) in the body frame)
        out[0] = x[0] + p.b * np.cos(x[4])
        out[1] = x[1] + p.b * np.sin(x[4])
        l_wb = p.a + p.b
        tan_delta = np.tan(x[2])
        r = x[3] * tan_delta / l_wb
        r_dot = (xdot[3] * tan_delta + x[3] * xdot[2] * (1.0 + tan_delta * tan_delta)) / l_wb
        out[3] = x[3]
        out[4] = p.b * r
        out[5] = r
        out[6] = xdot[3] - r * out[4]
        out[7] = p.b * r_dot + r * x[3]
    elif model == MB:  # states 3 and 10 are body-frame velocities
        out[3] = x[3]
        out[4] = x[10]
        out[5] = x[5]
        out[6] = xdot[3] - x[5] * x[10]
        out[7] = xdot[10] + x[5] * x[3]
    else:  # ST and STD: speed x[3] and slip angle x[6] at the centre of gravity
        v, beta = x[3], x[6]
        out[3] = v * np.cos(beta)
        out[4] = v * np.sin(beta)
        out[5] = x[5]
        # d/dt of body velocity plus the rotating-frame terms
        dvx = xdot[3] * np.cos(beta) - v * np.sin(beta) * xdot[6]
        dvy = xdot[3] * np.sin(beta) + v * np.cos(beta) * xdot[6]
        out[6] = dvx - x[5] * out[4]
        out[7] = dvy + x[5] * out[3]


@dataclass(frozen=True)
class Model:
    """One of CommonRoad's models: its id, state names, the Python reference and its initial state."""

    name: str
    id: int
    names: tuple[str, ...]
    reference: object  # the package's Python right-hand side f(x, u, p) -> list
    max_dt: float  # largest RK4 step that stays accurate [s] (measured: tests/test_integrate.py)

    def initial_state(
        self, p, x=0.0, y=0.0, yaw=0.0, speed=0.0, steer=0.0, yaw_rate=0.0, slip=0.0
    ) -> np.ndarray:
        """CommonRoad's own initialisation (init_ks/init_st/init_std/init_mb) from the core states."""
        core = [x, y, steer, speed, yaw, yaw_rate, slip]
        if self.id == KS:
            x0 = init_ks(core)
        elif self.id == ST:
            x0 = init_st(core)
        elif self.id == STD:
            x0 = init_std(core, p)
        else:
            x0 = init_mb(core, p)
        return np.asarray(x0, dtype=np.float64)


_CORE = ("x", "y", "delta", "v", "yaw", "yaw_rate", "slip")
_MB_NAMES = (
    "x", "y", "delta", "v_x", "yaw", "yaw_rate", "roll", "roll_rate", "pitch", "pitch_rate", "v_y", "z",
    "v_z", "roll_f", "roll_rate_f", "v_y_f", "z_f", "v_z_f", "roll_r", "roll_rate_r", "v_y_r", "z_r", "v_z_r",
    "omega_lf", "omega_rf", "omega_lr", "omega_rr", "delta_y_f", "delta_y_r",
)  # fmt: skip
MODELS: dict[str, Model] = {
    "ks": Model("ks", KS, _CORE[:5], _ks.vehicle_dynamics_ks, 0.01),
    "st": Model("st", ST, _CORE, _st.vehicle_dynamics_st, 0.005),
    "std": Model("std", STD, _CORE + ("omega_f", "omega_r"), _std.vehicle_dynamics_std, 0.002),
    "mb": Model("mb", MB, _MB_NAMES, _mb.vehicle_dynamics_mb, 0.005),
}


def get_model(name: str) -> Model:
    if name not in MODELS:
        raise ValueError(f"unknown vehicle model {name!r}; choose one of {', '.join(MODELS)}")
    return MODELS[name]
