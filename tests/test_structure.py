"""The package's shape, checked from its source: imports flow one way (no cycle between modules of
`pirem/`, counting imports inside functions too), no function is longer than 80 lines
(`pirem.loop.run`, Algorithm 1, under 60), and importing the package changes nothing outside
the process (no compilation cache switched on)."""
import ast
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "pirem")


def _modules() -> dict[str, str]:
    """pirem's module names -> their files (a package is its __init__.py)."""
    out = {}
    for base, dirs, files in os.walk(PKG, followlinks=False):
        dirs[:] = [d for d in dirs if d != "__pycache__" and not os.path.islink(os.path.join(base, d))]
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(base, f), ROOT)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(base, f)
    return out


def _imports(name: str, path: str, modules: set[str]) -> set[str]:
    """Every pirem module that ``name`` imports anywhere in its file (top level or in a function).
    ``from pirem import x`` counts as importing pirem.x where that is a module, else pirem."""
    tree = ast.parse(open(path).read())
    pkg = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                out.add(full if full in modules else base)
    return {m for m in out if m in modules and m != name}


def _with_parents(mods: set[str], modules: set[str]) -> set[str]:
    """Importing a.b.c runs a/__init__ and a/b/__init__ first: those edges count too."""
    out = set(mods)
    for m in mods:
        parts = m.split(".")
        out |= {".".join(parts[:k]) for k in range(1, len(parts)) if ".".join(parts[:k]) in modules}
    return out


def test_no_import_cycles_in_the_package():
    files = _modules()
    mods = set(files)
    graph = {m: _with_parents(_imports(m, f, mods), mods) - {m} for m, f in files.items()}
    # a package's __init__ is run before its submodules: the edge parent -> child is not a cycle
    # by itself, so drop edges from a module to the packages that contain it
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    assert "pirem.loop" in graph["pirem.train"], "the walker must see train's imports"
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_walker_finds_a_cycle_through_a_function_level_import(tmp_path):
    """The check above would fail on a cycle hidden in a function (checked on a made-up pair)."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("import pirem.b\n")
    b.write_text("def f():\n    from pirem import a\n")
    mods = {"pirem", "pirem.a", "pirem.b"}
    assert _imports("pirem.a", str(a), mods) == {"pirem.b"}
    assert _imports("pirem.b", str(b), mods) == {"pirem.a"}


def _functions():
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(open(path).read())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{name}.{node.name}", node.end_lineno - node.lineno + 1


def test_no_function_is_longer_than_80_lines_and_run_is_under_60():
    lengths = dict(_functions())
    long = {f: n for f, n in lengths.items() if n > 80}
    assert not long, f"functions over 80 lines: {long}"
    assert lengths["pirem.loop.run"] < 60


def test_importing_pirem_turns_on_no_compilation_cache():
    code = ("import pirem, pirem.train, pirem.diagnose, pirem.envs, jax; "
            "print(jax.config.jax_compilation_cache_dir)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={k: v for k, v in os.environ.items() if k != "PIREM_JAX_CACHE"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() in ("None", ""), r.stdout


def _kind_tests(tree, names: set[str]) -> list[int]:
    """Lines where code compares something to an effect kind's name (``kind == "spring"``,
    ``kind in ("deadzone", ...)``) or keys a dict literal by two or more kinds' names."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for c in [node.left, *node.comparators]:
                elts = list(c.elts) if isinstance(c, (ast.Tuple, ast.List, ast.Set)) else [c]
                if any(isinstance(k, ast.Constant) and k.value in names for k in elts):
                    out.append(node.lineno)
        elif isinstance(node, ast.Dict):
            if sum(isinstance(k, ast.Constant) and k.value in names for k in node.keys) >= 2:
                out.append(node.lineno)
    return out


def test_no_module_tests_an_effect_kind_by_name_outside_the_registry():
    """Effect kinds are dispatched through pirem.effects' registry (a record per kind): no other
    module compares a kind to its name or keeps its own table keyed by kinds."""
    from pirem.effects import KINDS
    names = set(KINDS)
    bad = {name: lines for name, path in _modules().items() if name != "pirem.effects"
           for lines in [_kind_tests(ast.parse(open(path).read()), names)] if lines}
    assert not bad, f"effect kinds tested by name outside pirem.effects: {bad}"


def test_the_kind_walker_finds_a_comparison_and_a_table():
    """The check above would fail on each form (checked on made-up code)."""
    names = {"spring", "deadzone"}
    code = ('if e.kind == "spring":\n    pass\nok = k in ("deadzone",)\nT = {"spring": 1, "deadzone": 2}\n'
            'fine = x == "geom"\n')
    assert _kind_tests(ast.parse(code), names) == [1, 3, 4]


def test_the_loop_is_one_module_of_at_most_350_lines_and_none_over_450():
    sizes = {name: sum(1 for _ in open(path)) for name, path in _modules().items()}
    assert sizes["pirem.loop"] <= 350, sizes["pirem.loop"]
    big = {name: n for name, n in sizes.items() if n > 450}
    assert not big, f"modules over 450 lines: {big}"


def test_every_local_link_in_the_readme_and_docs_resolves():
    import glob
    import re
    missing = []
    for md in [os.path.join(ROOT, "README.md")] + glob.glob(os.path.join(ROOT, "docs", "**", "*.md"), recursive=True):
        for m in re.finditer(r"\]\(([^)#:]+)(#[^)]*)?\)", open(md).read()):
            if not os.path.exists(os.path.normpath(os.path.join(os.path.dirname(md), m.group(1)))):
                missing.append(f"{os.path.relpath(md, ROOT)} -> {m.group(1)}")
    assert not missing, missing


def test_every_benchmark_script_imports():
    """Each ``benchmarks/*.py`` imports (its module level: the names it takes from ``pirem``), as
    when run as a script, with its own folder on the path; a renamed function fails here, not
    in the middle of a long experiment."""
    bench = os.path.join(ROOT, "benchmarks")
    code = ("import importlib.util, sys\n"
            f"sys.path[:0] = [{bench!r}, {ROOT!r}]\n"
            "for path in sys.argv[1:]:\n"
            "    spec = importlib.util.spec_from_file_location('bench_module', path)\n"
            "    spec.loader.exec_module(importlib.util.module_from_spec(spec))\n")
    scripts = sorted(os.path.join(bench, f) for f in os.listdir(bench) if f.endswith(".py"))
    out = subprocess.run([sys.executable, "-c", code, *scripts], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
