"""The WarehouseSTL data model: STL language, geometry and episode files.

Light by design: it needs only numpy, protobuf and the mcap libraries, so a consumer who
downloads and reads the corpus never installs a simulator or a planner.
"""

__version__ = "0.4.0"

from schemas.errors import ConfigError, WarehouseSTLError

__all__ = ["ConfigError", "WarehouseSTLError", "__version__"]
