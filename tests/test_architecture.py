"""Imports run one way (docs: ARCHITECTURE.md's layering), checked on the source with ``ast``.

* every pushjax module sits in exactly one layer of ARCHITECTURE.md's table "Layers, bottom to top"
  (read from the file itself), and every import between pushjax modules goes to the same layer or a
  lower one;
* the module-level imports of pushjax and hardware form no cycle (within a layer imports may go
  either way, but not round);
* pushjax never imports hardware; nothing in pushjax outside ``pushjax/cli`` imports the CLI;
* only the allowed importers import ``pushjax.settings`` (the root config, just below the CLI) and
  ``pushjax.train``;
* the car side of hardware, function-level imports included, reaches only the standard library, numpy,
  mujoco, pyserial and pushjax's light modules (no JAX), and its ROS node only the standard library
  and the ROS 1 Python packages (it runs under the ROS interpreter); the rest of hardware reaches no
  more at module level (the MPC binding, ``hardware.mpc_controller``, is imported inside
  ``make_controller``);
* every function-level import, in pushjax and hardware, says why it is there (a comment on its
  line or the line above);
* the registry's ``"module:attribute"`` names point at library modules that define them.

Every import statement counts, at module or function level, and so do ``importlib.import_module``
and ``__import__`` calls with a literal name. Importing a module runs its packages' ``__init__``
too, so those count as imported. Pure AST, plus a few subprocesses that import the light modules.
"""

from __future__ import annotations

import ast
import dataclasses
import io
import re
import subprocess
import sys
import tokenize
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pushjax", "hardware")

# Modules that may import these (a name covers its submodules); any other module of pushjax or
# hardware that does fails. experiments/ and tests/ sit above both and are not checked.
ALLOWED_IMPORTERS = {
    "pushjax.settings": ("pushjax.cli", "hardware.mpc_controller"),
    "pushjax.train": ("pushjax.cli", "pushjax.settings"),
    "pushjax.cli": ("pushjax.cli",),
}
# The modules the car runs (hardware/__init__.py and hardware/README.md), with everything they import.
CAR_SIDE = (
    "hardware.car",
    "hardware.receiver",
    "hardware.protocol",
    "hardware.keys",
    "hardware.limits",
    "hardware.udp",
    "hardware.signals",
    "hardware.adapters",
    "hardware.sender",
    "hardware.simulator",
    "hardware.fault_proxy",
    "hardware.ros",
    "hardware.vesc_guard",
)
# pushjax modules that import only the standard library and numpy: the car side may import these.
LIGHT_PUSHJAX = ("pushjax", "pushjax.registry", "pushjax.cyclelog")
LIGHT_THIRD_PARTY = ("numpy",)
# mujoco: the `mujoco` adapter and the simulator; serial (pyserial): the `vesc_serial` adapter
CAR_THIRD_PARTY = ("numpy", "mujoco", "serial")
# The ROS node (hardware.ros, started by the `ros` adapter under the ROS interpreter) and what it imports.
ROS_NODE = "hardware.ros"
ROS_THIRD_PARTY = ("rospy", "rosgraph", "std_msgs", "genmsg", "genpy", "geometry_msgs")
# The one hardware module that may load JAX, and only when an ``mpc_*`` controller is asked for.
MPC_BINDING = "hardware.mpc_controller"


@dataclasses.dataclass(frozen=True)
class Import:
    target: str  # a dotted module name
    line: int
    end_line: int
    in_function: bool
    statement: bool  # an import statement (not an importlib call)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def project_modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_package(name: str) -> bool:
    return project_modules()[name].name == "__init__.py"


class _Visitor(ast.NodeVisitor):
    def __init__(self, module: str):
        self.module, self.depth, self.found = module, 0, []

    def _add(self, target, node, statement=True):
        self.found.append(Import(target, node.lineno, node.end_lineno or node.lineno, self.depth > 0, statement))

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node):
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node):
        base = node.module or ""
        if node.level:  # relative: from the module's own package
            package = self.module.split(".")
            if not _is_package(self.module):
                package = package[:-1]
            package = package[: len(package) - node.level + 1]
            base = ".".join(package + ([base] if base else []))
        # `from pushjax import registry` imports the module pushjax.registry; the package counts as a
        # target only for a name it defines itself (its __init__ runs either way: see _with_parents)
        submodules = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in project_modules()]
        if len(submodules) < len(node.names):
            self._add(base, node)
        for name in submodules:
            self._add(name, node)

    def visit_Call(self, node):
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if (
            name in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            self._add(node.args[0].value, node, statement=False)
        self.generic_visit(node)


@cache
def imports_of(module: str) -> tuple[Import, ...]:
    visitor = _Visitor(module)
    visitor.visit(ast.parse(project_modules()[module].read_text(), str(project_modules()[module])))
    return tuple(visitor.found)


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _with_parents(name: str) -> list[str]:
    """``name`` and the packages whose ``__init__`` importing it runs, those of the project only."""
    parts = name.split(".")
    return [m for m in (".".join(parts[:i]) for i in range(1, len(parts) + 1)) if m in project_modules()]


def reach(roots, function_level: bool) -> tuple[set[str], dict[str, str]]:
    """(project modules, {third-party top-level name: a project module importing it}) that importing
    ``roots`` can load, following function-level imports too when ``function_level``."""
    seen, third, todo = set(), {}, [m for r in roots for m in _with_parents(r)]
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        for imp in imports_of(module):
            if imp.in_function and not function_level:
                continue
            top = imp.target.split(".")[0]
            if top in PACKAGES:
                todo += [m for m in _with_parents(imp.target) if m not in seen]
            elif top not in sys.stdlib_module_names and top != "__future__":
                third.setdefault(top, module)
    return seen, third


def _where(module: str, imp: Import) -> str:
    return f"{project_modules()[module].relative_to(ROOT)}:{imp.line} imports {imp.target}"


ARCHITECTURE = ROOT / "ARCHITECTURE.md"
LAYERS_HEADING = "## Layers, bottom to top"


@cache
def layer_table() -> tuple[tuple[str, tuple[str, ...]], ...]:
    """((layer, its modules' names as written), ...), bottom first, from the table under
    ARCHITECTURE.md's LAYERS_HEADING: the ``layer`` column and the backticked names of ``modules``."""
    lines = ARCHITECTURE.read_text().splitlines()
    assert LAYERS_HEADING in lines, f"ARCHITECTURE.md has no heading {LAYERS_HEADING!r}"
    table = []
    for line in lines[lines.index(LAYERS_HEADING) + 1 :]:
        if line.startswith("|"):
            table.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif table or line.startswith("#"):  # the table ends at its first other line
            break
    header, rule, *rows = table
    assert set("".join(rule)) <= set("-: "), f"the layer table's second row is no rule: {rule}"
    layer, modules = header.index("layer"), header.index("modules")
    return tuple((row[layer], tuple(re.findall(r"`([^`]+)`", row[modules]))) for row in rows)


def _covers(entry: str, module: str) -> bool:
    """Whether the table's name ``entry`` covers ``module``: ``sim/`` the package pushjax.sim and its
    submodules, ``config`` the module pushjax.config only, ``__init__`` the package pushjax itself."""
    if entry == "__init__":
        return module == "pushjax"
    if entry.endswith("/"):
        return _within(module, "pushjax." + entry[:-1].replace("/", "."))
    return module == "pushjax." + entry


@cache
def layer_of(module: str) -> int | None:
    """The index (0 the bottom) of the one layer whose row covers ``module``; None for none or more."""
    found = [i for i, (_, entries) in enumerate(layer_table()) if any(_covers(e, module) for e in entries)]
    return found[0] if len(found) == 1 else None


def _project_module(target: str) -> str | None:
    """The project module that importing ``target`` loads (an importlib string may name more)."""
    parts = target.split(".")
    return next((m for m in (".".join(parts[:i]) for i in range(len(parts), 0, -1)) if m in project_modules()), None)


def test_the_modules_are_found():
    names = project_modules()
    assert {"pushjax.registry", "pushjax.cyclelog", "pushjax.cli", "hardware.car", MPC_BINDING} <= set(names)
    assert all(m in names for m in CAR_SIDE + LIGHT_PUSHJAX), "a module this test names has moved"
    assert len(names) > 60


def test_the_layer_table_names_existing_modules():
    table = layer_table()
    names = [name for name, _ in table]
    assert len(table) >= 5 and len(set(names)) == len(names), f"the layer table reads as {names}"
    for name, entries in table:
        assert entries, f"layer {name} lists no modules"
        for entry in entries:
            module = "pushjax" if entry == "__init__" else "pushjax." + entry.rstrip("/").replace("/", ".")
            assert module in project_modules(), f"layer {name} lists `{entry}`: there is no {module}"
            assert entry.endswith("/") == (entry != "__init__" and _is_package(module)), (
                f"layer {name} lists `{entry}`: write a package with a slash (`sim/`), a module without"
            )


def test_every_pushjax_module_is_in_exactly_one_layer():
    table = layer_table()
    bad = []
    for module in project_modules():
        if _within(module, "pushjax"):
            layers = [name for name, entries in table if any(_covers(e, module) for e in entries)]
            if len(layers) != 1:
                bad.append(f"{module}: {layers or 'no layer'}")
    assert not bad, f"each pushjax module belongs in one row of {ARCHITECTURE.name}'s layer table:\n" + "\n".join(bad)


def test_imports_run_down_the_layers():
    """Every import between pushjax modules (function-level ones and importlib strings too) goes to
    the importer's layer or a lower one; the packages whose ``__init__`` it runs count as well."""
    table = layer_table()
    bad = []
    for module in project_modules():
        if not _within(module, "pushjax") or layer_of(module) is None:  # the test above names it
            continue
        for imp in imports_of(module):
            target = _project_module(imp.target) if _within(imp.target, "pushjax") else None
            for loaded in _with_parents(target) if target else ():
                if layer_of(loaded) is not None and layer_of(loaded) > layer_of(module):
                    bad.append(
                        f"{_where(module, imp)}: {loaded} is in layer {table[layer_of(loaded)][0]}, "
                        f"above {module}'s {table[layer_of(module)][0]}"
                    )
    assert not bad, "imports that run up the layers:\n" + "\n".join(sorted(set(bad)))


def module_graph() -> dict[str, set[str]]:
    """{module: the project modules its module-level imports load}: each target, and the packages
    above it whose ``__init__`` runs first, but not the importer's own packages (already running)."""
    graph = {}
    for module in project_modules():
        own = set(_with_parents(module))
        graph[module] = set()
        for imp in imports_of(module):
            target = _project_module(imp.target)
            if imp.in_function or target is None:
                continue
            graph[module] |= {m for m in _with_parents(target) if m == target or m not in own} - {module}
    return graph


def test_module_level_imports_form_no_cycle():
    graph, state, stack = module_graph(), {}, []  # state: 1 on the stack, 2 done

    def visit(module):
        state[module] = 1
        stack.append(module)
        for other in sorted(graph[module]):
            if state.get(other) == 1:
                return stack[stack.index(other) :] + [other]
            if other not in state and (cycle := visit(other)):
                return cycle
        stack.pop()
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state and (cycle := visit(module)):
            raise AssertionError("module-level imports run round: " + " -> ".join(cycle))
    assert sum(map(len, graph.values())) > 100  # the graph was read


def test_pushjax_never_imports_hardware():
    bad = [
        _where(m, i)
        for m in project_modules()
        if _within(m, "pushjax")
        for i in imports_of(m)
        if _within(i.target, "hardware")
    ]
    assert not bad, "pushjax sits below hardware:\n" + "\n".join(bad)


@pytest.mark.parametrize("target", sorted(ALLOWED_IMPORTERS))
def test_upper_layers_are_imported_only_from_above(target):
    allowed = ALLOWED_IMPORTERS[target]
    bad = [
        _where(m, i)
        for m in project_modules()
        if not any(_within(m, a) for a in allowed)
        for i in imports_of(m)
        if _within(i.target, target) and not _within(m, target)
    ]
    assert not bad, f"only {', '.join(allowed)} may import {target}:\n" + "\n".join(bad)


def test_the_car_side_loads_no_jax():
    roots = [m for m in project_modules() if any(_within(m, c) for c in CAR_SIDE)]  # each adapter too
    modules, third = reach([m for m in roots if not _within(m, ROS_NODE)], function_level=True)
    assert not any(_within(m, ROS_NODE) for m in modules), "the car process imports the ROS node's modules"
    hardware_loop = sorted(
        m for m in modules if m in ("hardware.control_loop", "hardware.controllers", "hardware.poses", MPC_BINDING)
    )
    assert not hardware_loop, f"the car side reaches the control loop's modules {hardware_loop}"
    heavy = sorted(m for m in modules if _within(m, "pushjax") and m not in LIGHT_PUSHJAX)
    assert not heavy, f"the car side reaches pushjax modules beyond {LIGHT_PUSHJAX}: {heavy}"
    extra = {name: by for name, by in third.items() if name not in CAR_THIRD_PARTY}
    assert not extra, f"the car side imports third-party packages beyond {CAR_THIRD_PARTY}: {extra}"
    node_modules, node_third = reach([m for m in roots if _within(m, ROS_NODE)], function_level=True)
    assert {m for m in node_modules if _within(m, "hardware")} <= {"hardware", "hardware.silence"} | {
        m for m in node_modules if _within(m, ROS_NODE)
    }, f"the ROS node reaches {sorted(node_modules)}"
    assert set(node_third) == set(ROS_THIRD_PARTY), f"the ROS node imports {node_third}"


def test_the_light_pushjax_modules_import_only_the_standard_library_and_numpy():
    modules, third = reach(LIGHT_PUSHJAX, function_level=True)
    assert modules <= set(LIGHT_PUSHJAX), f"they reach {sorted(modules - set(LIGHT_PUSHJAX))}"
    extra = {name: by for name, by in third.items() if name not in LIGHT_THIRD_PARTY}
    assert not extra, f"third-party imports beyond {LIGHT_THIRD_PARTY}: {extra}"


def test_hardware_loads_pushjax_jax_code_only_through_the_mpc_binding():
    """At module level, every hardware module but the MPC binding stays light: the control loop runs
    its baselines without JAX, and ``make_controller`` imports the binding for ``mpc_*`` names."""
    roots = [m for m in project_modules() if _within(m, "hardware") and m != MPC_BINDING]
    modules, third = reach(roots, function_level=False)
    assert MPC_BINDING not in modules
    heavy = sorted(m for m in modules if _within(m, "pushjax") and m not in LIGHT_PUSHJAX)
    assert not heavy, f"hardware reaches pushjax modules beyond {LIGHT_PUSHJAX} at import: {heavy}"
    assert not {"jax", "flax", "optax"} & set(third), third
    binding = {
        i.target
        for m in project_modules()
        if _within(m, "hardware")
        for i in imports_of(m)
        if i.in_function and _within(i.target, MPC_BINDING)
    }
    assert binding == {MPC_BINDING}  # make_controller's import: the test above would pass vacuously without it


def _commented_lines(source: str) -> set[int]:
    return {
        tok.start[0] for tok in tokenize.generate_tokens(io.StringIO(source).readline) if tok.type == tokenize.COMMENT
    }


def test_function_level_imports_say_why():
    bad = []
    for module, path in project_modules().items():
        comments = _commented_lines(path.read_text())
        for imp in imports_of(module):
            if imp.in_function and imp.statement and not comments & set(range(imp.line - 1, imp.end_line + 1)):
                bad.append(_where(module, imp))
    assert not bad, (
        "a function-level import needs a comment on its line or the line above saying why it is "
        "not at the top (an optional or heavy dependency):\n" + "\n".join(sorted(bad))
    )


def test_function_level_imports_in_pushjax_are_third_party():
    """Inside pushjax a function-level import of pushjax hides a layering edge: it belongs at the top
    (or the function belongs in another layer)."""
    bad = [
        _where(m, i)
        for m in project_modules()
        if _within(m, "pushjax")
        for i in imports_of(m)
        if i.in_function and i.target.split(".")[0] in PACKAGES
    ]
    assert not bad, "\n".join(bad)


def _registry_entries():
    tree = ast.parse((ROOT / "pushjax" / "registry.py").read_text())
    specs = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and ":" in node.value
            and node.value.startswith("pushjax.")
            and " " not in node.value
        ):
            specs.append(node.value)
    return specs


def test_the_registry_names_library_modules_that_define_its_classes():
    specs = _registry_entries()
    assert len(specs) >= 6
    for spec in specs:
        module, _, attribute = spec.partition(":")
        assert module in project_modules(), spec
        assert not any(_within(module, t) for t in ALLOWED_IMPORTERS), f"{spec}: the registry sits below {module}"
        tree = ast.parse(project_modules()[module].read_text())
        defined = {n.name for n in tree.body if isinstance(n, (ast.ClassDef, ast.FunctionDef))}
        defined |= {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
        assert attribute in defined, f"{spec}: {module} defines no {attribute}"


def test_hardware_mpc_names_come_from_the_registry():
    from hardware.controllers import MPC_NAMES
    from pushjax import registry

    assert MPC_NAMES == tuple(f"mpc_{n}" for n in registry.CONTROLLERS)


@pytest.mark.parametrize("module", ["pushjax.registry", "pushjax.cyclelog", "hardware.car", "hardware.control_loop"])
def test_light_modules_import_without_jax(module):
    code = (
        f"import sys, {module}; heavy = sorted(m for m in ('jax', 'flax', 'optax', 'mujoco') if m in sys.modules); "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"import {module} loads {out.stdout.strip()}"
