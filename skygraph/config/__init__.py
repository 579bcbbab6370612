"""The configuration files of `../shared/CONTRACT.md`: camera.yaml, site.yaml,
vehicle.yaml and a detector's parameters.

Each file's fields are defined once, on a pydantic model (skygraph.config.files
says what they share): `CameraFile`, `SiteFile`, `VehicleFile`, `DetectorFile`.
The loaders read a file through its model into the frozen dataclass the
estimation takes (skygraph.frontend.types), with errors `FILE: field: what is
wrong`; the writers give the files simulate writes; skygraph.config.schemas
writes each model's JSON Schema to docs/schemas/.
"""

from skygraph.config.camera import CameraFile, load_camera, save_camera
from skygraph.config.files import load_yaml_mapping, require_file
from skygraph.config.site import DEFAULT_SURVEY_SIGMA_M, SiteFile, feature_spread, load_site, site_to_yaml
from skygraph.config.vehicle import VehicleFile, load_vehicle, vehicle_to_yaml

__all__ = [
    "CameraFile", "DEFAULT_SURVEY_SIGMA_M", "SiteFile", "VehicleFile", "feature_spread", "load_camera",
    "load_site", "load_vehicle", "load_yaml_mapping", "require_file", "save_camera", "site_to_yaml",
    "vehicle_to_yaml",
]
