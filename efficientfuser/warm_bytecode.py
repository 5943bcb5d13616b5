"""``make venv``'s last step: byte-compile the modules the project imports, once.

The venv is installed with ``pip install --no-compile``: pip would otherwise compile every one
of the dependencies' ~12,700 Python files, though the demo and the tests import only ~4,500
modules. This imports those with bytecode writing switched on
(``sys.dont_write_bytecode``, which the machine's PYTHONDONTWRITEBYTECODE sets), so that each
later process reads the cached bytecode instead of compiling what it imports. A module left
out here still works: a process that imports it compiles it in memory. The install is faster
this way, and the imports after it as fast.

    python -m efficientfuser.warm_bytecode
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import warnings

# imported lazily by the project (exports, loggers, reports, the tests), so not reached by
# importing its modules alone
LAZY_IMPORTS = (
    "torch.onnx",
    "onnx",
    "onnxruntime",
    "onnxscript",
    "lightning.pytorch",
    "tensorboard",
    "matplotlib.pyplot",
    "imageio.v2",
    "fvcore.nn",
    "pytest",
)


def main() -> int:
    sys.dont_write_bytecode = False
    warnings.simplefilter("ignore")  # import-time deprecation notices
    for name in LAZY_IMPORTS:
        importlib.import_module(name)
    import efficientfuser

    names = [info.name for info in pkgutil.walk_packages(efficientfuser.__path__, "efficientfuser.")]
    for name in names:
        importlib.import_module(name)
    print(f"byte-compiled the imports of {len(names)} project modules ({len(sys.modules)} modules in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
