"""Print the service's wire JSON schema (the pydantic models of exoassist.service.schema) to stdout.

Used by ``npm run gen-types`` (frontend/scripts/gen-types.mjs) and by tests/test_wire_types.py;
run with the repository's interpreter: ``.venv/bin/python frontend/scripts/dump_schema.py``.
"""

from __future__ import annotations

import json
import sys

from exoassist.service.schema import wire_json_schema


def main() -> int:
    json.dump(wire_json_schema(), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
