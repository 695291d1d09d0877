"""Builds the package with ciql.v1's gRPC stubs generated from ../proto (the same .proto
files ciqld is built from): messages (*_pb2.py with .pyi types from protoc), services
(*_pb2_grpc.py, typed by mypy-protobuf's .pyi). Nothing generated is checked in."""

import os
import shutil
import sys
import sysconfig
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent / "proto"


class BuildWithStubs(build_py):
    def run(self) -> None:
        super().run()
        from grpc_tools import protoc  # a build requirement (pyproject.toml)

        protos = sorted(str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / "ciql" / "v1").glob("*.proto"))
        if not protos:
            raise SystemExit(f"no .proto files under {PROTO_ROOT / 'ciql' / 'v1'}: build from a ciql checkout")
        out = Path(self.build_lib)
        (out / "ciql" / "v1").mkdir(parents=True, exist_ok=True)
        include = os.path.join(os.path.dirname(protoc.__file__), "_proto")
        # mypy-protobuf's plugin, from this interpreter's scripts folder (a venv need not be
        # activated) or else PATH.
        plugin = shutil.which("protoc-gen-mypy_grpc", path=os.pathsep.join(
            [sysconfig.get_path("scripts"), os.path.dirname(sys.executable), os.environ.get("PATH", "")]))
        if plugin is None:
            raise SystemExit("protoc-gen-mypy_grpc (mypy-protobuf, a build requirement) is not installed")
        args = [
            "grpc_tools.protoc",
            f"--plugin=protoc-gen-mypy_grpc={plugin}",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={out}",
            f"--pyi_out={out}",
            f"--grpc_python_out={out}",
            f"--mypy_grpc_out={out}",
            *protos,
        ]
        if protoc.main(args) != 0:
            raise SystemExit("protoc failed on " + " ".join(protos))
        (out / "ciql" / "v1" / "__init__.py").write_text('"""Generated from proto/ciql/v1 at build time."""\n')


setup(cmdclass={"build_py": BuildWithStubs})
