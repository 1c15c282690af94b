"""What every benchmark here ends with: the JSON result printed, and written to ``--json`` when given."""

from __future__ import annotations

import json
import os
from typing import Any, Optional


def emit_json(result: dict[str, Any], path: Optional[str]) -> None:
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text + "\n")
