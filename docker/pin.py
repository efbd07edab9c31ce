"""Print pyproject.toml's pin of a package (`python3 docker/pin.py torch` -> torch==2.13.0), so bootstrap.sh and the
images install the versions the project pins without writing them a second time (the `[tool.bullettime]` no-deps
list too)."""
import sys
import tomllib
from pathlib import Path

pyproject = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
project = pyproject["project"]
wanted = sys.argv[1]
for req in [*project["dependencies"], *sum(project["optional-dependencies"].values(), []),
            *pyproject["tool"]["bullettime"]["no-deps"]]:
    if req.split("==")[0].split("[")[0].strip().lower() == wanted.lower():
        print(req)
        break
else:
    sys.exit(f"pyproject.toml pins no {wanted}")
