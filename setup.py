"""The wheel carries the shipped models, their cards, the recipes and the sample city.

pyproject.toml holds the project's metadata; this file only adds the build step that copies the
checkout's ``recipes/`` and ``sample_data/`` into the built package as ``slicecli/bundled/``
(slicecli.models.catalog reads them there), keeping the layout, so a recipe's relative paths
(``../sample_data/...``) resolve inside the wheel as in the checkout. An editable install copies
nothing: it reads the checkout's folders. Files git ignores (ONNX exports cached beside the
weights, temporaries) stay out.
"""

import fnmatch
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

BUNDLED = ("recipes", "sample_data")  # slicecli.models.catalog.BUNDLED
IGNORED = ("*.onnx", "*.onnx.lock", "*.tmp", "*.pyc", "__pycache__", ".DS_Store")


class BuildWithBundle(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        here = Path(__file__).resolve().parent
        dest = Path(self.build_lib) / "slicecli" / "bundled"
        shutil.rmtree(dest, ignore_errors=True)  # a stale build/ must not keep files removed since
        for name in BUNDLED:
            shutil.copytree(here / name, dest / name,
                            ignore=lambda _d, names: [n for n in names if any(fnmatch.fnmatch(n, p) for p in IGNORED)])


setup(cmdclass={"build_py": BuildWithBundle})
