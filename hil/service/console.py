"""The web console (web/, docs in web/README.md) served by the service: the page at `/`, its
own modules and style sheet under `/console/`, and uPlot's files, installed by npm from
web/package-lock.json into web/node_modules (scripts/env.sh), under `/vendor/uplot/`.

Every response of the console carries the Content-Security-Policy `default-src 'self'`: the
page loads nothing from elsewhere and runs no inline script, so a note or a name that holds
HTML could not run anything even if it were ever put into the page as HTML. None of these
files holds data, so the door leaves them open like /docs."""

import re
from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse

WEB = Path(__file__).resolve().parent.parent.parent / "web"
UPLOT = WEB / "node_modules" / "uplot" / "dist"
CONSOLE_CSP = "default-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
PAGE = "/"
PREFIXES = ("/console/", "/vendor/uplot/")
OWN_FILE = re.compile(r"[a-z0-9_-]+\.(js|css|svg)")
UPLOT_FILE = re.compile(r"uPlot\.(esm\.js|min\.css)")
TYPES = {"js": "text/javascript", "css": "text/css", "svg": "image/svg+xml"}


def _file(folder: Path, name: str, pattern: re.Pattern) -> FileResponse:
    path = folder / name
    if not pattern.fullmatch(name) or not path.is_file():
        hint = " (scripts/env.sh installs it with npm)" if folder == UPLOT else ""
        raise HTTPException(404, f"no console file {name!r}{hint}")
    return FileResponse(path, media_type=TYPES[name.rsplit(".", 1)[1]],
                        headers={"content-security-policy": CONSOLE_CSP,
                                 "cache-control": "no-cache"})


def mount_console(app: FastAPI) -> None:
    """Add the console's routes to `app` (none of them in the OpenAPI document)."""

    @app.get(PAGE, include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(WEB / "index.html", media_type="text/html",
                            headers={"content-security-policy": CONSOLE_CSP,
                                     "cache-control": "no-cache"})

    @app.get(PREFIXES[0] + "{name}", include_in_schema=False)
    def own(name: str) -> FileResponse:
        return _file(WEB, name, OWN_FILE)

    @app.get(PREFIXES[1] + "{name}", include_in_schema=False)
    def uplot(name: str) -> FileResponse:
        return _file(UPLOT, name, UPLOT_FILE)
