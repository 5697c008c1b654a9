"""Checks that python/Cargo.lock pins every crate it shares with the workspace at a version
the workspace's lock has, so the Python package builds the same dependency tree as `qphil` (one
target folder serves both, and nothing is resolved anew at build time). CI runs it; on a
mismatch it prints the two versions and the command that regenerates the lock."""

import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = re.compile(r'\[\[package\]\]\nname = "([^"]+)"\nversion = "([^"]+)"')


def versions(lock: pathlib.Path) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for name, version in PACKAGE.findall(lock.read_text()):
        found.setdefault(name, set()).add(version)
    return found


def main() -> int:
    workspace = versions(ROOT / "Cargo.lock")
    python = versions(ROOT / "python" / "Cargo.lock")
    differ = sorted(n for n in python.keys() & workspace.keys() if not python[n] <= workspace[n])
    for name in differ:
        print(f"python/Cargo.lock: {name} {sorted(python[name])}, the workspace has {sorted(workspace[name])}")
    if differ:
        print(
            "regenerate it from the workspace's lock:\n"
            "  cp Cargo.lock python/Cargo.lock && "
            "cargo metadata --manifest-path python/Cargo.toml --format-version 1 >/dev/null",
            file=sys.stderr,
        )
        return 1
    print(f"python/Cargo.lock: {len(python)} crates, the {len(python.keys() & workspace.keys())} shared ones at the workspace's versions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
