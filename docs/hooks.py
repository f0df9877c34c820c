"""mkdocs hooks for the reference pages (named in mkdocs.yml, excluded from the site).

``<!-- modules: PKG [except MODULE ...] -->`` on a page expands to one mkdocstrings directive per module of
the package, found on disk at build time: a module another engineer adds appears in the
reference without editing the page, and names a package re-exports are not rendered twice
(``show_submodules`` on the package would render ``PolicyClient`` under ``rnrdp_client``
and again under ``rnrdp_client.client``).

The docstrings cross-reference in Sphinx roles (``:class:`PolicyClient```), which
mkdocstrings leaves as literal text; the rendered HTML drops the role and keeps the code.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

MARKER = re.compile(r"^<!-- modules: ([\w.]+)((?: except [\w.]+)*) -->$", re.MULTILINE)


ROOT = Path(__file__).resolve().parents[1]
FOLDERS = (".", "server", "client", "sim_clients")  # mkdocstrings' paths in mkdocs.yml


def package_dir(package: str) -> Path:
    for folder in FOLDERS:
        if (ROOT / folder / package / "__init__.py").is_file():
            return ROOT / folder / package
    spec = importlib.util.find_spec(package)  # a top-level package is located, not imported
    if spec is None or not spec.submodule_search_locations:
        raise ValueError(f"hooks: package {package} not found")
    return Path(next(iter(spec.submodule_search_locations)))


def modules_of(package: str) -> list[str]:
    root = package_dir(package)
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if any(p.startswith("_") and p != "__init__" for p in parts):
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names.append(".".join((package, *parts)))
    return names


def expand(match: re.Match) -> str:
    package = match.group(1)
    left_out = set(match.group(2).split(" except ")[1:])
    blocks = []
    for name in modules_of(package):
        if name in left_out:
            continue
        opts = "    options:\n      members: false\n" if name == package else ""
        blocks.append(f"::: {name}\n{opts}")
    return "\n".join(blocks)


def on_page_markdown(markdown: str, **kwargs) -> str:
    return MARKER.sub(expand, markdown)


def on_page_content(html: str, **kwargs) -> str:
    # ":class:<code>~a.b.C</code>" -> "<code>C</code>"; ":mod:<code>a.b</code>" -> "<code>a.b</code>"
    html = re.sub(r":(?:py:)?(?:mod|class|meth|func|attr|data|exc|obj|const):(?=<code>)", "", html)
    return re.sub(r"<code>~(?:\w+\.)*(\w+)</code>", r"<code>\1</code>", html)
