"""The project's module structure: no import circle, no module using another's private name.

Every import counts, also one inside a function (a lazy import still ties two modules)."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("cavr_jax", "envs", "train", "eval")


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _resolve(name: str, modules) -> str | None:
    """The project module `name` refers to (a module, or the module holding that attribute)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _project_imports(path, modules):
    """(imported module, private names taken from it, aliases of project modules)."""
    tree = ast.parse(path.read_text())
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out, aliases = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = _resolve(a.name, modules)
                if target:
                    out.append((target, ()))
                    if a.asname:
                        aliases[a.asname] = target
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in modules:  # a submodule
                    out.append((full, ()))
                    aliases[a.asname or a.name] = full
                    continue
                target = _resolve(base, modules)
                if target:
                    private = (a.name,) if a.name.startswith("_") else ()
                    out.append((target, private))
    return out, aliases, tree


def _graph():
    modules = _modules()
    graph, private = {}, []
    for name, path in modules.items():
        imports, aliases, tree = _project_imports(path, modules)
        graph[name] = {t for t, _ in imports if t != name}
        for target, names in imports:
            if names and target != name:
                private.append(f"{name} imports {names[0]} from {target}")
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__") and aliases[node.value.id] != name):
                private.append(f"{name} uses {aliases[node.value.id]}.{node.attr}")
    return graph, private


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    graph, _ = _graph()
    assert len(graph) > 50  # every module was found
    assert _cycles(graph) == []


def test_no_private_name_crosses_modules():
    _, private = _graph()
    assert private == []


def test_the_checks_can_fail():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_console_script_points_at_the_cli_main():
    """`cavr` (pyproject's [project.scripts]) resolves to the CLI's main function."""
    import importlib
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module, _, attr = scripts["cavr"].partition(":")
    main = getattr(importlib.import_module(module), attr)
    from eval.cli.main import main as cli_main

    assert main is cli_main
