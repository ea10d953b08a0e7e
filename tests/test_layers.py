"""The package's layering (docs/architecture.md), read from the source with ``ast``: imports go
one way, and a package-internal import inside a function only guards an optional extra."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "fourdvla"

# Each top-level unit and the units it may import (module level or inside functions).
ALLOWED = {
    "geometry": set(),
    "jobs": set(),
    "durable": set(),
    "hardware": set(),
    "observation": {"geometry"},
    "normalize": {"observation"},
    "calibration": {"geometry", "observation"},
    "model": {"geometry", "hardware", "normalize", "observation"},
    "sampling": {"model"},
    "policy": {"model", "normalize", "observation", "sampling"},
    "sim": {"geometry"},
    "synthetic": {"geometry"},
    "smoke": {"model", "policy", "synthetic"},
    "data": {
        "calibration",
        "durable",
        "geometry",
        "jobs",
        "model",
        "normalize",
        "observation",
        "sampling",
        "sim",
    },
    "synthetic_droid": {"data", "geometry", "sim"},
    "train": {"data", "durable", "hardware", "model"},
    "eval": {"client", "durable", "hardware", "jobs", "model", "policy", "serve", "sim"},
    "serve": {"calibration", "data", "geometry", "hardware", "observation", "policy"},
    "client": {"serve"},
    "experiments": {
        "data",
        "durable",
        "eval",
        "geometry",
        "hardware",
        "jobs",
        "model",
        "sampling",
        "sim",
        "train",
    },
    "demo": {"data", "experiments", "hardware", "train"},
    "calibration_check": {"calibration", "data", "geometry", "sim"},
}
EXTRAS = ("sim", "train", "serve", "droid", "rlds", "ray", "h5py", "LIBERO", "robosuite", "extra")


def modules():
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        yield path, parts[0], ast.parse(path.read_text())


def project_imports(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fourdvla"):
            yield node, node.module.split(".")[1] if "." in node.module else None


def test_imports_go_one_way():
    wrong = []
    for path, unit, tree in modules():
        if unit in ("cli", "__init__"):  # the command line uses everything; the root is empty
            continue
        for node, target in project_imports(tree):
            if target is None:  # `from fourdvla import x`: name the submodule instead
                wrong.append(f"{path.name}:{node.lineno} imports from the package root")
            elif target != unit and target not in ALLOWED[unit]:
                wrong.append(f"{path.relative_to(SRC)}:{node.lineno} {unit} -> {target}")
    assert not wrong, "imports against the layering:\n" + "\n".join(wrong)


def test_an_import_inside_a_function_guards_an_optional_extra():
    unexplained = []
    for path, _, tree in modules():
        lines = path.read_text().splitlines()
        for function in ast.walk(tree):
            if not isinstance(function, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node, _ in project_imports(function):
                said = " ".join(lines[max(0, node.lineno - 2) : node.end_lineno])
                if "#" not in said or not any(extra in said for extra in EXTRAS):
                    unexplained.append(f"{path.relative_to(SRC)}:{node.lineno}")
    assert not unexplained, "function-level imports without an extra named:\n" + "\n".join(
        unexplained
    )


def test_no_module_is_over_500_lines_and_no_function_over_100():
    long_modules = [
        f"{p.relative_to(SRC)} {n}"
        for p, _, _ in modules()
        if (n := len(p.read_text().splitlines())) > 500
    ]
    long_functions = [
        f"{p.relative_to(SRC)}:{f.name} {f.end_lineno - f.lineno + 1}"
        for p, _, tree in modules()
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef) and f.end_lineno - f.lineno + 1 > 100
    ]
    assert not long_modules and not long_functions, (long_modules, long_functions)
