"""Sphinx configuration for the sb3-cai documentation (Markdown pages through MyST)."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

from sb3_cai.version import __version__

project = "sb3-cai"
author = "sb3-cai developers"
copyright = "2026, sb3-cai developers"
release = __version__
version = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "make_*.py"]
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "description"
suppress_warnings = ["myst.header"]
nitpicky = False

html_theme = "furo"
html_title = f"sb3-cai {__version__}"
html_static_path = ["_static"]
