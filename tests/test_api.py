"""The package's shape: the front door, the public/private boundary, the layers' import order, the CLI."""

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

import duhsls_jax as dj
from duhsls_jax import cli

PACKAGE = Path(dj.__file__).parent
# Each layer imports only from the layers before it.
LAYERS = ("validation", "linalg", "model", "control", "studies", "cli")
NAMEDTUPLE_API = {"_fields", "_replace", "_asdict", "_make"}  # public, despite the underscore


def test_every_public_name_imports_and_all_is_literal_and_sorted():
    assert dj.__all__ == sorted(dj.__all__) and len(set(dj.__all__)) == len(dj.__all__)
    for name in dj.__all__:
        assert getattr(dj, name) is not None, name
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    (assign,) = [n for n in tree.body if isinstance(n, ast.Assign) and n.targets[0].id == "__all__"]
    assert isinstance(assign.value, ast.List)  # a literal list, not computed


def test_import_prints_nothing_and_changes_no_jax_setting():
    script = (
        "import jax\n"
        "names = ('jax_enable_x64', 'jax_numpy_dtype_promotion', 'jax_numpy_rank_promotion',"
        " 'jax_num_cpu_devices', 'jax_compilation_cache_dir', 'jax_platforms')\n"
        "before = {n: getattr(jax.config, n) for n in names}\n"
        "import duhsls_jax, duhsls_jax.studies.montecarlo, duhsls_jax.studies.tuning\n"
        "after = {n: getattr(jax.config, n) for n in names}\n"
        "assert before == after, (before, after)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == ""


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        yield path, parts[:-1] if parts[-1] == "__init__" else parts, parts[-1] == "__init__"


def _imports(path, parts, is_package):
    """(module below duhsls_jax as a list, imported names) for every import of the package's own modules."""
    package = list(parts if is_package else parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - node.level + 1] if node.level > 1 else package
            module = base + (node.module.split(".") if node.module else [])
            yield module, [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("duhsls_jax"):
            yield node.module.split(".")[1:], [a.name for a in node.names]


def test_no_module_imports_a_private_name_from_another():
    offences = []
    for path, parts, is_package in _modules():
        for module, names in _imports(path, parts, is_package):
            offences += [f"{'.'.join(parts)}: {'.'.join(module)}.{n}" for n in names if n.startswith("_")
                         and n != "__version__"]
            offences += [f"{'.'.join(parts)}: {'.'.join(module)}" for m in module if m.startswith("_")]
    assert offences == []


def test_no_attribute_access_to_private_names_of_other_modules():
    offences = []
    for path, parts, is_package in _modules():
        tree = ast.parse(path.read_text())
        imported = {a.asname or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level
                    for a in n.names}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                    and not node.attr.startswith("__") and node.attr not in NAMEDTUPLE_API
                    and isinstance(node.value, ast.Name) and node.value.id in imported):
                offences.append(f"{'.'.join(parts)}: {node.value.id}.{node.attr}")
    assert offences == []


def test_subpackages_import_only_downwards():
    offences = []
    for path, parts, is_package in _modules():
        if not parts or parts[0] not in LAYERS:
            continue  # the front door imports from everything
        layer = LAYERS.index(parts[0])
        for module, _ in _imports(path, parts, is_package):
            if module and module[0] in LAYERS and LAYERS.index(module[0]) > layer:
                offences.append(f"{'.'.join(parts)} imports {'.'.join(module)}")
    assert offences == []


@pytest.mark.parametrize("command", ["simulate", "solve", "reproduce", "montecarlo", "tune"])
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.build_parser().parse_args([command, "--help"])
    assert stop.value.code == 0
    assert f"usage: duhsls {command}" in capsys.readouterr().out


def test_library_modules_print_nothing_and_parse_no_arguments():
    offences = []
    for path, parts, _ in _modules():
        if parts and parts[0] == "cli":
            continue
        tree = ast.parse(path.read_text())
        offences += [f"{'.'.join(parts)}: print" for n in ast.walk(tree)
                     if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "print"]
        offences += [f"{'.'.join(parts)}: {a.name}" for n in ast.walk(tree) if isinstance(n, ast.Import)
                     for a in n.names if a.name in ("argparse", "tqdm")]
    assert offences == []


def test_named_indices_agree_with_the_names():
    assert [s.name.lower() for s in dj.State] == list(dj.STATE_NAMES)
    assert [c.name.lower() for c in dj.Control] == [n.lower() for n in dj.CONTROL_NAMES]
    names = {"POSITION": ("x_s", "y_s"), "ANGLES": ("eps", "theta1", "theta2", "eta1", "eta2"),
             "COORDINATES": dj.STATE_NAMES[:7], "RATES": dj.STATE_NAMES[7:]}
    for group, expected in names.items():
        assert dj.STATE_NAMES[getattr(dj, group)] == expected, group
    assert dj.CONTROL_NAMES[dj.THRUSTS] == ("P1", "P2")
    assert dj.CONTROL_NAMES[dj.THRUST_ANGLES] == ("lambda1", "lambda2")


def _documented_api():
    """{namespace: [names]} of docs/api.md: a "## `namespace`" heading, then "- `name`: ..." lines."""
    import re

    api, namespace = {}, None
    for line in (PACKAGE.parent / "docs" / "api.md").read_text().splitlines():
        if heading := re.fullmatch(r"## `([\w.]+)`", line):
            namespace = heading[1]
            api[namespace] = []
        elif (entry := re.match(r"- `(\w+)`: ", line)) and namespace:
            api[namespace].append(entry[1])
    return api


def test_docs_api_lists_every_export_and_nothing_else():
    api = _documented_api()
    assert set(api) == {"duhsls_jax", "duhsls_jax.ilqr", "duhsls_jax.montecarlo", "duhsls_jax.tuning",
                        "duhsls_jax.reproduce"}
    for namespace, names in api.items():
        module = dj
        for part in namespace.split(".")[1:]:
            module = getattr(module, part)
        assert len(names) == len(set(names)), namespace
        assert sorted(names) == sorted(module.__all__), namespace


def test_subpackages_export_their_modules_only():
    import duhsls_jax.control
    import duhsls_jax.model
    import duhsls_jax.studies

    for package in (duhsls_jax.model, duhsls_jax.control, duhsls_jax.studies):
        assert all(inspect.ismodule(getattr(package, name)) for name in package.__all__), package.__name__
