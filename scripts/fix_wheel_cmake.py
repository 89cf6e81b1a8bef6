"""Repair the include paths that the ROS 2 PyPI wheels export in their cmake files.

The wheels were built in a manylinux container: their exported cmake targets name
`/opt/python/cp311-cp311/include/python3.11` and that interpreter's numpy include
folder, which do not exist here and stop cmake's generate step. This rewrites those
paths, inside the virtual environment only, to this interpreter's real ones.
Idempotent: a second run finds nothing to change.
"""
import pathlib
import re
import sys
import sysconfig

import numpy

BUILD_PREFIX = re.compile(r"/opt/python/cp311-cp311/(include/python3\.11|lib/python3\.11/site-packages/numpy/_core/include)")


def main() -> int:
    venv = pathlib.Path(sys.prefix)
    replacements = {
        "include/python3.11": sysconfig.get_paths()["include"],
        "lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
    }
    changed = 0
    for path in (venv / "share").glob("*/cmake/*.cmake"):
        text = path.read_text()
        new = BUILD_PREFIX.sub(lambda m: replacements[m.group(1)], text)
        if new != text:
            path.write_text(new)
            changed += 1
    print(f"fix_wheel_cmake: rewrote build-machine include paths in {changed} cmake files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
