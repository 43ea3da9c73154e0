"""The page of a gallery folder: ``index.html`` (the template in ``viewer/`` with the
gallery's data inside) and the viewer's files beside it."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path
from string import Template
from typing import Any

#: the page's own files (index.html, gallery.js, gallery.css) and the vendored three.js
VIEWER = Path(__file__).with_name("viewer")
#: what of VIEWER a gallery folder holds, under viewer/ (index.html is filled in instead)
SHIPPED = ("gallery.js", "gallery.css", "three/three.min.js", "three/LICENSE", "three/README.md")
#: version of the page data: bumped when gallery.js reads it differently
DATA_FORMAT = 1


def page_json(data: dict[str, Any]) -> str:
    """``data`` as JSON that can sit inside ``<script type="application/json">``: ``<`` is
    escaped, so no text of the data (a file named ``</script>``) ends the element."""
    return json.dumps(data, ensure_ascii=False, allow_nan=False).replace("<", "\\u003c")


def write_page(folder: Path, data: dict[str, Any]) -> None:
    """``folder/index.html`` showing ``data`` (title, about, entries: see gallery.js) and
    ``folder/viewer/``."""
    for name in SHIPPED:
        (folder / "viewer" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(VIEWER / name, folder / "viewer" / name)
    template = Template((VIEWER / "index.html").read_text(encoding="utf-8"))
    text = template.substitute(
        title=html.escape(data["title"]), about=html.escape(data["about"]), data=page_json(data)
    )
    (folder / "index.html").write_text(text, encoding="utf-8")
