"""The package's layout, read from its source with ``ast``: the reference modules never reach into native code,
only the facade ``motionparallax.accel`` is imported from outside it, module-level imports have no cycle, and
every choice list has one source."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "motionparallax"
PURE = ("coding", "agent", "envs", "sources", "depth")  # the reference modules: plain torch
FACADE = "motionparallax.accel"
FACADE_USERS = (
    "motionparallax.runtime.factory",
    "motionparallax.runtime.schema",
    "motionparallax.apps.",
)  # who may import the facade
ALLOWED = {"motionparallax.sources.rig.emulator": {"motionparallax.accel.build_cache"}}  # the rig's firmware build


def _modules() -> dict[str, tuple[Path, ast.Module]]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = (path, ast.parse(path.read_text(), str(path)))
    return out


MODULES = _modules()


def _package_of(name: str) -> str:
    return name if MODULES[name][0].name == "__init__.py" else name.rpartition(".")[0]


def _imports(name: str, tree: ast.AST, top_level_only: bool = False) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``tree`` (inside functions too, unless ``top_level_only``); ``from
    a import b`` names ``a.b`` where that is a module of the package, else ``a``."""
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if top_level_only and inner:
                continue
            if isinstance(child, ast.Import):
                found.extend((child.lineno, a.name) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    pkg = _package_of(name).split(".")
                    base = ".".join(pkg[: len(pkg) - child.level + 1] + ([base] if base else []))
                for a in child.names:
                    full = f"{base}.{a.name}"
                    found.append((child.lineno, full if full in MODULES else base))
            visit(child, inner)

    visit(tree, False)
    return found


def _is_pure(name: str) -> bool:
    return any(name == f"motionparallax.{p}" or name.startswith(f"motionparallax.{p}.") for p in PURE)


def test_only_the_facade_of_accel_is_imported_from_outside_it_and_the_pure_modules_import_none():
    wrong = []
    for name, (path, tree) in MODULES.items():
        if name == FACADE or name.startswith(FACADE + "."):
            continue
        for line, target in _imports(name, tree):
            if target != FACADE and not target.startswith(FACADE + "."):
                continue
            if target in ALLOWED.get(name, ()):
                continue
            if target == FACADE and not _is_pure(name) and name.startswith(FACADE_USERS):
                continue
            wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}")
    assert not wrong, "native code reached from outside motionparallax.accel's facade:\n" + "\n".join(wrong)


def test_the_pure_modules_name_nothing_native_in_their_code():
    """Identifiers only (docstrings and comments may say where the native implementations are)."""
    wrong = []
    for name, (path, tree) in MODULES.items():
        if not _is_pure(name):
            continue
        for node in ast.walk(tree):
            ids = []
            if isinstance(node, ast.Name):
                ids = [node.id]
            elif isinstance(node, ast.Attribute):
                ids = [node.attr]
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                ids = [node.name]
            elif isinstance(node, ast.arg):
                ids = [node.arg]
            elif isinstance(node, ast.keyword) and node.arg:
                ids = [node.arg]
            elif isinstance(node, ast.alias):
                ids = [node.name, node.asname or ""]
            wrong += [f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {i}" for i in ids if "native" in i.lower()]
    assert not wrong, "\n".join(wrong)


def test_module_level_imports_have_no_cycle():
    graph = {
        name: {t for _, t in _imports(name, tree, top_level_only=True) if t in MODULES and t != name}
        for name, (_, tree) in MODULES.items()
    }
    state, stack, cycles = {}, [], []

    def dfs(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m) :] + [m])
            elif m not in state:
                dfs(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            dfs(n)
    assert not cycles, "import cycles:\n" + "\n".join(" → ".join(c) for c in cycles)


def _choice_lists():
    from motionparallax import accel
    from motionparallax.agent import features
    from motionparallax.envs import vergence

    return {
        "motionparallax.accel": [accel.BACKENDS],
        "motionparallax.agent.features": [features.SCALINGS, features.TRANSFORMS],
        "motionparallax.envs.vergence": [vergence.COMBINE],
    }


def test_every_choice_list_has_one_source():
    """No module spells out a copy of BACKENDS, SCALINGS, TRANSFORMS or COMBINE (the config schema included)."""
    sources = _choice_lists()
    lists = {frozenset(c): owner for owner, cs in sources.items() for c in cs}
    seen = {}
    for name, (path, tree) in MODULES.items():
        for node in ast.walk(tree):
            if (
                isinstance(node, (ast.Tuple, ast.List, ast.Set))
                and len(node.elts) > 1
                and all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.elts)
            ):
                choices = frozenset(e.value for e in node.elts)
                if choices in lists:
                    seen.setdefault((name, lists[choices], choices), []).append(
                        f"{path.relative_to(PACKAGE.parent)}:{node.lineno}"
                    )
    # the owner's own assignment is the one spelling of each list; any other is a copy
    extra = [loc for (name, owner, _), locs in seen.items() for loc in (locs[1:] if name == owner else locs)]
    assert not extra, "choice lists spelt out again (import them instead):\n" + "\n".join(extra)


@pytest.mark.parametrize(
    "key,owner,index",
    [
        ("coder.backend", "motionparallax.accel", 0),
        ("agent.feature_scaling", "motionparallax.agent.features", 0),
        ("agent.feature_transform", "motionparallax.agent.features", 1),
        ("task.combine", "motionparallax.envs.vergence", 0),
    ],
)
def test_the_config_schema_offers_the_same_choices(key, owner, index):
    from motionparallax.runtime import schema

    rules = [table[key] for table in vars(schema).values() if isinstance(table, dict) and key in table]
    assert len(rules) == 1 and set(rules[0].choices) == set(_choice_lists()[owner][index])


def test_the_native_classes_add_no_state_or_constructor():
    """What lets accelerate() give a built module its native class in place, state_dict unchanged."""
    from motionparallax import accel

    for ref, native in accel.registry().items():
        assert native.__bases__ == (ref,), native
        assert "__init__" not in vars(native) and "__slots__" not in vars(native), native
