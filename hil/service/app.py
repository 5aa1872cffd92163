"""The service's application: `create_app(config)` builds the FastAPI app around one rig, one
store and one run manager, behind the door of hil.service.security; uvicorn serves it (`hil
serve`), and tests drive it in process through httpx's ASGI transport as well.

The API is under /api; /docs is Swagger UI served from the service itself (the files of the
npm package swagger-ui-dist, pinned in web/package-lock.json and installed by scripts/env.sh;
nothing from a CDN) with a Content-Security-Policy that allows only
what that page loads: its script, its style sheet, its images and the OpenAPI document, all
from this origin."""

import contextlib
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, Response

import hil
from hil.errors import NotFound
from hil.experiment.rundir import RunDirectory
from hil.loop import shm
from hil.service import errors
from hil.service.console import WEB, mount_console
from hil.service.estop import router as estop_router
from hil.service.frames import TicketStore
from hil.service.rig_api import router as rig_router
from hil.service.runs import MAX_DURATION_S, Rig, RunManager, prune
from hil.service.runs_api import router as runs_router
from hil.service.security import BODY_LIMIT, Door, TokenBook, default_hosts, is_loopback
from hil.service.setups import router as setups_router
from hil.service.setups import setup_schema
from hil.service.store import Store
from hil.service.stream import StreamSource, stream_router
from hil.service.traces import router as traces_router

_logger = logging.getLogger("hil.service")
ASSETS = WEB / "node_modules" / "swagger-ui-dist"
ASSET_NAME = re.compile(r"[A-Za-z0-9_.-]+\.(js|css|png)")
DOCS_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
            "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
API_CSP = "default-src 'none'; frame-ancestors 'none'"
LOG_NAME = "service.log"
GB = 10**9


@dataclass
class ServiceConfig:
    """What `hil serve` was told: the data directory (store, run directories, token, log),
    the bind address, the rig, the loosest safety profile a run may ask for (None: the rig's
    default), the hosts `Host` may name (empty: the defaults), the disk budget of the run
    directories (bytes), the body limit (bytes) and the service's own token."""

    data_dir: Path
    token: str
    host: str = "127.0.0.1"
    port: int = 8000
    rig: Rig = field(default_factory=lambda: Rig("lockstep"))
    profile: str | None = None
    allowed_hosts: tuple = ()
    disk_budget: int = 20 * GB
    max_duration_s: float = MAX_DURATION_S  # the longest run a request may start
    body_limit: int = BODY_LIMIT

    @property
    def hosts(self) -> tuple:
        return tuple(dict.fromkeys((*default_hosts(self.host), *self.allowed_hosts)))


@dataclass
class Service:
    """What the routes reach through `request.app.state.hil`."""

    config: ServiceConfig
    store: Store
    runs: RunManager
    tickets: TicketStore = field(default_factory=TicketStore)
    captures: dict = field(default_factory=dict)  # run id -> its newest capture read

    def stream_source(self, run_id: str) -> StreamSource:
        """What the stream of run `run_id` reads: the active run's session (its ring while
        it holds it), else the run directory of an ended run; NotFound for no such run."""
        rid = int(run_id) if run_id.isdigit() and len(run_id) < 19 else 0
        active = self.runs.active
        if active is not None and active.id == rid:
            return StreamSource.of_session(active.session)
        if rid < 1:
            raise NotFound(f"no run {run_id!r}")
        return StreamSource(RunDirectory(self.store.run(rid, record=False)["run_dir"]))

    def prune(self, ended: bool = False) -> list[int]:
        """Keep the disk budget; `ended`: called by the active run's thread once its record is
        stored (no other run can start before that thread is gone, so none is active)."""
        active = self.runs.active
        return prune(self.store, self.config.disk_budget,
                     None if ended or active is None or active.ended else active.id)


def service_log(data_dir: Path) -> logging.Handler:
    """The service's log file in the data directory (its own lines and the runs')."""
    handler = logging.FileHandler(Path(data_dir) / LOG_NAME)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    return handler


def create_app(config: ServiceConfig) -> FastAPI:
    """The application of the module's docstring. Opening it marks the runs a dead service
    left live as interrupted; its lifespan starts the rig (a `sim` rig's process) and, at the
    end, stops the active run and the rig."""
    data = Path(config.data_dir)
    store = Store(data)
    interrupted = store.mark_interrupted()
    runs = RunManager(store, config.rig, data / "runs", loosest_profile=config.profile,
                      max_duration_s=config.max_duration_s,
                      estop_dir=data)
    service = Service(config, store, runs)
    runs.on_end = lambda: service.prune(ended=True)
    if interrupted:
        _logger.info("runs left live by an earlier service, now interrupted: %s", interrupted)

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        for prefix, names in shm.remove_stale().items():  # what a killed service's runs left
            _logger.info("removed the stale shared memory of %s: %s", prefix, ", ".join(names))
        config.rig.open()
        service.prune()
        try:
            yield
        finally:
            runs.close()
            config.rig.close()
            store.close()

    app = FastAPI(title="hil service", version=hil.__version__, lifespan=lifespan,
                  docs_url=None, redoc_url=None,
                  description="The dual-arm rig's service: setups, runs, their history "
                              "(docs/service.md).")
    app.state.hil = service
    errors.install(app)
    errors.document(app)
    app.include_router(setups_router)
    app.include_router(runs_router)
    app.include_router(estop_router)
    app.include_router(rig_router)
    app.include_router(traces_router)
    # Beyond loopback a stream needs a ticket, as a read there needs a token.
    app.include_router(stream_router(service.stream_source, allowed_hosts=config.hosts,
                                     tickets=service.tickets,
                                     ticket_required=lambda: not is_loopback(config.host)))

    @app.get("/api/health", tags=["service"], summary="version, rig and state (no token)")
    def health() -> dict:
        active = runs.active
        live = None if active is None or active.ended else active.live()
        return {"status": "ok", "version": hil.__version__, "rig": config.rig.kind,
                "rig_name": config.rig.name, "profile": config.rig.default_profile,
                "loosest_profile": runs.loosest.name,
                "state": "idle" if live is None else live["state"],
                "run": None if live is None else active.id,
                "estop_latched": runs.estop_latch.latched is not None}

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(DOCS_PAGE, headers={"content-security-policy": DOCS_CSP})

    @app.get("/docs/init.js", include_in_schema=False)
    def docs_init() -> Response:
        return Response(DOCS_INIT, media_type="text/javascript")

    @app.get("/docs/assets/{name}", include_in_schema=False)
    def docs_asset(name: str) -> FileResponse:
        path = ASSETS / name
        if not ASSET_NAME.fullmatch(name) or not path.is_file():
            raise HTTPException(404, f"no asset {name!r}")
        return FileResponse(path)

    @app.middleware("http")
    async def plain_headers(request, call_next):
        response = await call_next(request)
        response.headers.setdefault("content-security-policy", API_CSP)
        response.headers["x-content-type-options"] = "nosniff"
        return response

    _openapi = app.openapi

    def openapi() -> dict:
        """FastAPI's document, with the setup models' schemas among its components (the
        setup bodies refer to them)."""
        if app.openapi_schema is None:
            doc = _openapi()
            schema = setup_schema()
            schema.pop("$schema", None)
            defs = schema.pop("$defs", {})
            components = doc.setdefault("components", {}).setdefault("schemas", {})
            components.update({k: _retarget(v) for k, v in defs.items()})
            components["Setup"] = _retarget(schema)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
    mount_console(app)
    app.add_middleware(Door, tokens=TokenBook(config.token, store), allowed_hosts=config.hosts,
                       loopback=is_loopback(config.host), body_limit=config.body_limit)
    return app


def _retarget(node):
    """JSON Schema `$defs` references as OpenAPI component references."""
    if isinstance(node, dict):
        return {k: (v.replace("#/$defs/", "#/components/schemas/") if k == "$ref" else
                    _retarget(v)) for k, v in node.items()}
    if isinstance(node, list):
        return [_retarget(v) for v in node]
    return node


DOCS_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>hil service: API</title>
<link rel="stylesheet" href="/docs/assets/swagger-ui.css">
<link rel="icon" type="image/png" href="/docs/assets/favicon-32x32.png"></head>
<body><div id="swagger-ui"></div>
<script src="/docs/assets/swagger-ui-bundle.js"></script>
<script src="/docs/init.js"></script></body></html>
"""

# No validator badge (it would load an image from elsewhere); the standalone preset's top
# bar is left out with it.
DOCS_INIT = """window.ui = SwaggerUIBundle({
  url: "/openapi.json", dom_id: "#swagger-ui", deepLinking: true, validatorUrl: null,
  presets: [SwaggerUIBundle.presets.apis], layout: "BaseLayout"
});
"""
