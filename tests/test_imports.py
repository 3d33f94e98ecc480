"""The package's layers, read from the source: each module imports only from its own layer
or the ones before it (envs -> core -> eval -> rundir -> train/evaluate/plots -> cli ->
experiments), there is no import cycle, the project's own imports sit at the top of each
module (none hidden in a function to dodge a cycle), and no generic code tests an env name."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV_NAMES = ("pendulum", "fetch_reach")
# (module prefix, layer): the longest matching prefix decides
LAYERS = [
    ("envs", 0),
    ("sacla_jax.settings", 0),
    ("sacla_jax.version", 0),
    ("sacla_jax.core", 1),
    ("sacla_jax.eval", 2),
    ("sacla_jax.rundir", 3),
    ("sacla_jax.progress", 4),
    ("sacla_jax.train", 4),
    ("sacla_jax.evaluate", 4),
    ("sacla_jax.plots", 4),
    ("sacla_jax.bench", 4),
    ("sacla_jax.cli", 5),
    ("sacla_jax.cli.parsers", 1),  # only the config: --help answers without the rest
    ("sacla_jax.__main__", 6),
    ("sacla_jax", 6),  # the package itself: its lazy attributes reach anything below
    ("experiments", 7),
]
# modules that may import project modules inside a function: the package's lazy attributes,
# and the command line's dispatch (the commands load JAX: --help and --version do not)
LAZY_OK = {"sacla_jax", "sacla_jax.cli"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    files = [p for top in ("envs", "sacla_jax", "experiments") for p in (ROOT / top).rglob("*.py")]
    return {module_name(p): p for p in files}


def layer(name: str) -> int:
    matches = [(len(prefix), rank) for prefix, rank in LAYERS if name == prefix or name.startswith(prefix + ".")]
    assert matches, f"{name}: no layer; add it to LAYERS"
    return max(matches)[1]


def imports_of(path: Path, modules: dict) -> list[tuple[str, bool]]:
    """(imported project module, at module level?) for every import in the file. `from a.b
    import c` counts as a.b.c where that is a module, else as a.b."""
    tree = ast.parse(path.read_text())
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                     for a in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in ("envs", "sacla_jax", "experiments"):
                found.append((name, id(node) in top_level))
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {name: {target for target, _ in imports_of(path, modules) if target in modules}
            for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle as a list of modules, or None (depth-first search with colours)."""
    colour, stack = {}, []

    def visit(node):
        colour[node] = "grey"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt) == "grey":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in colour and (cycle := visit(nxt)):
                return cycle
        colour[node] = "black"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in colour and (cycle := visit(node)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_there_is_no_import_cycle():
    graph = import_graph()
    assert len(graph) > 30  # the walk found the package
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph))}"


def test_each_module_imports_only_from_its_layer_or_the_ones_before():
    wrong = [f"{src} (layer {layer(src)}) imports {dst} (layer {layer(dst)})"
             for src, targets in import_graph().items() for dst in targets if layer(dst) > layer(src)]
    assert not wrong, "\n".join(wrong)


def test_envs_import_nothing_from_sacla_jax():
    graph = import_graph()
    wrong = [f"{src} imports {dst}" for src, targets in graph.items() if src.split(".")[0] == "envs"
             for dst in targets if not dst.startswith("envs")]
    assert not wrong, wrong


def test_project_imports_sit_at_the_top_of_each_module():
    modules = project_modules()
    deferred = [f"{name}: {target}" for name, path in modules.items() if name not in LAZY_OK
                for target, top in imports_of(path, modules) if not top]
    assert not deferred, "imports inside functions:\n" + "\n".join(deferred)


def _env_name_tests(tree: ast.AST) -> list[int]:
    """Lines where a comparison tests a string that is an env name (== / != / in)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for part in [node.left, *node.comparators]:
                consts = part.elts if isinstance(part, ast.Tuple | ast.List | ast.Set) else [part]
                if any(isinstance(c, ast.Constant) and c.value in ENV_NAMES for c in consts):
                    lines.append(node.lineno)
    return lines


@pytest.mark.parametrize("source, planted", [("if env == 'pendulum': pass", True),
                                             ("if name in ('fetch_reach', 'x'): pass", True),
                                             ("default = 'pendulum'", False)])
def test_the_env_name_check_sees_a_comparison(source, planted):
    assert bool(_env_name_tests(ast.parse(source))) == planted


def test_generic_code_tests_no_env_name():
    found = [f"{name}:{line}" for name, path in project_modules().items() if name.startswith("sacla_jax")
             for line in _env_name_tests(ast.parse(path.read_text()))]
    assert not found, f"env names tested in generic code (let the env say it instead): {found}"


def test_importing_every_module_starts_no_jax_backend():
    """sacla_jax.configure() sets the CPU device count and XLA flags, which JAX reads when
    its backends start: a module that computes with JAX at import would start them first."""
    import subprocess
    import sys

    names = sorted(n for n in project_modules() if not n.endswith("__main__"))
    code = ("import importlib, sys\nfrom jax._src import xla_bridge\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "    if xla_bridge.backends_are_initialized():\n"
            "        sys.exit(f'importing {name} started a JAX backend')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
