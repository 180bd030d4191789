"""Generate the Python code of the ``trisystem.v1`` contracts from ``proto/`` with grpcio-tools.

The generated modules land in ``trisystem/v1/`` (git-ignored); ``make proto`` runs this, and a test
compares a fresh generation against what is on disk so stale code fails loudly.
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parent.parent
PROTO_DIR = ROOT / "proto"


def proto_files() -> list[Path]:
    """Every ``.proto`` file of the contracts, sorted."""
    return sorted((PROTO_DIR / "trisystem" / "v1").glob("*.proto"))


def generate(out_dir: Path) -> list[Path]:
    """Write ``*_pb2.py``, ``*_pb2.pyi`` and ``*_pb2_grpc.py`` for every contract under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    well_known = resources.files("grpc_tools") / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_DIR}",
        f"-I{well_known}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *map(str, proto_files()),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {PROTO_DIR}")
    return sorted((out_dir / "trisystem" / "v1").glob("*_pb2*.py*"))


def main() -> int:
    """Generate into the repository root so the modules import as ``trisystem.v1.*``."""
    files = generate(ROOT)
    print(f"generated {len(files)} files in {ROOT / 'trisystem' / 'v1'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
