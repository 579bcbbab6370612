"""JSON Schemas of the configuration files, generated from their models.

`json_schemas()` gives each file's schema (JSON Schema 2020-12, as editors such
as VS Code's YAML extension read them); `write_json_schemas(folder)` writes them
as `<name>.schema.json`. The committed copies in docs/schemas/ are checked
against the models by tests/test_config.py; after changing a model, write them
again:

    .venv/bin/python -m skygraph.config.schemas [FOLDER]

camera.yaml is OpenCV FileStorage: its schema describes the fields as read (a
matrix as its rows, cols, dt and data).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pydantic import BaseModel

from skygraph.config.camera import CameraFile
from skygraph.config.detector import DetectorFile
from skygraph.config.site import SiteFile
from skygraph.config.vehicle import VehicleFile

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: docs/schemas/ of the repository.
DEFAULT_FOLDER = Path(__file__).resolve().parents[2] / "docs" / "schemas"
#: File name stem -> the model of that file.
FILE_MODELS: dict[str, type[BaseModel]] = {
    "camera": CameraFile,
    "detector": DetectorFile,
    "site": SiteFile,
    "vehicle": VehicleFile,
}


def json_schema(model: type[BaseModel]) -> dict:
    """The JSON Schema of a file's model (what a file may hold, as it is validated)."""
    return {"$schema": JSON_SCHEMA_DIALECT, **model.model_json_schema(mode="validation")}


def json_schemas() -> dict[str, dict]:
    """File name stem -> its JSON Schema, for every model of FILE_MODELS."""
    return {name: json_schema(model) for name, model in FILE_MODELS.items()}


def schema_text(schema: dict) -> str:
    """A schema as the committed files hold it: indented, keys in the model's order."""
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def write_json_schemas(folder: str | Path = DEFAULT_FOLDER) -> list[Path]:
    """Write `<name>.schema.json` for every file model into `folder`; the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, schema in json_schemas().items():
        path = folder / f"{name}.schema.json"
        path.write_text(schema_text(schema), encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    for written_path in write_json_schemas(*sys.argv[1:2]):
        print(written_path)
