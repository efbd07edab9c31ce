"""Print pyproject.toml's pin of a package (`python3 docker/pin.py torch` -> torch==2.13.0), so the images
install the versions the project pins without writing them a second time."""
import sys
import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
wanted = sys.argv[1]
for req in [*project["dependencies"], *sum(project["optional-dependencies"].values(), [])]:
    if req.split("==")[0].split("[")[0].strip().lower() == wanted.lower():
        print(req)
        break
else:
    sys.exit(f"pyproject.toml pins no {wanted}")
