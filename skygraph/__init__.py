"""skygraph: configuration, pipelines, CLI, logs and reports.

Wires `frontend`, `datasets` and `estimation` together; I/O lives here.
"""

__version__ = "0.1.0"
