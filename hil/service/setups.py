"""The setup routes: setups stored by slug name, every version kept, validated by the setup
models and their second-stage checks (hil.experiment.setup.setup_from_dict) with the same
{field, reason} errors as `hil run --json`; a body is the setup's JSON form or, with
`Content-Type: application/toml`, the text of a setup file (examples/*.toml)."""

import json
import re
import tomllib
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request

from hil.errors import FieldError, SetupInvalid
from hil.experiment.child import build_parts
from hil.experiment.setup import setup_from_dict
from hil.experiment.setup_model import Setup
from hil.loop.core import Loop, LoopConfig

SLUG = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
SLUG_TEXT = "[a-z0-9][a-z0-9._-]{0,63}"
TOML = "application/toml"
SETUP_BODY = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/Setup"}},
    TOML: {"schema": {"type": "string", "description": "a setup file's TOML text"}}}}}

router = APIRouter(prefix="/api", tags=["setups"])


def setup_schema() -> dict:
    """The setup file's JSON Schema (draft 2020-12), the one `hil schema` prints."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            **Setup.model_json_schema()}


def slug_of(text: str) -> str:
    """A name for URLs from a setup's `name`: lower case, runs of other characters as `-`."""
    slug = re.sub(r"[^a-z0-9._-]+", "-", text.lower()).strip("-._")[:64].rstrip("-._")
    return slug or "setup"


def check_slug(name: str, field: str = "name") -> str:
    if not SLUG.fullmatch(name):
        raise SetupInvalid([FieldError(field, f"must match {SLUG_TEXT} (lower-case letters, "
                                              f"digits, '.', '_', '-'), got {name!r}")])
    return name


async def read_setup(request: Request) -> tuple[dict, str | None]:
    """The request's setup as plain data, and its TOML text when it came as one; SetupInvalid
    (field `body`) for a body that is neither."""
    raw = await request.body()
    kind = request.headers.get("content-type", "application/json").split(";")[0].strip()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SetupInvalid([FieldError("body", f"not UTF-8 text (byte {raw[exc.start]:#04x} "
                                               f"at offset {exc.start})")]) from None
    try:
        if kind == TOML:
            data, source = tomllib.loads(text), text
        elif kind in ("application/json", ""):
            data, source = json.loads(text), None
        else:
            raise SetupInvalid([FieldError("body", f"Content-Type {kind!r}: a setup is "
                                                   f"application/json or {TOML}")])
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        what = "TOML" if kind == TOML else "JSON"
        raise SetupInvalid([FieldError("body", f"not valid {what}: {exc}")]) from None
    except RecursionError:
        raise SetupInvalid([FieldError("body", "nested too deeply to be a setup")]) from None
    if not isinstance(data, dict):
        raise SetupInvalid([FieldError("body", "a setup is an object (a table)")])
    return data, source


def _store(request: Request):
    return request.app.state.hil.store


def _who(request: Request) -> str | None:
    return request.scope.get("hil.who", {}).get("name")


async def _save(request: Request, name: str | None) -> dict:
    data, source = await read_setup(request)
    try:
        setup = setup_from_dict(data)
    except SetupInvalid:
        raise
    except (ValueError, ArithmeticError, TypeError) as exc:  # a check the values broke
        raise SetupInvalid([FieldError("body", f"refused by the setup's checks: "
                                               f"{type(exc).__name__}: {exc}")]) from None
    name = check_slug(name) if name is not None else slug_of(setup.name)
    version = _store(request).put_setup(name, setup.to_dict(), source, _who(request))
    return _store(request).setup(name, version)


NameQuery = Query(None, description=f"the setup's name in URLs ({SLUG_TEXT}); default: "
                                    "derived from the setup's `name`")
NamePath = Path(description=f"the setup's name ({SLUG_TEXT})")


@router.get("/setups", summary="every setup, its latest version")
def list_setups(request: Request) -> list[dict]:
    return _store(request).setups()


@router.post("/setups", status_code=201, openapi_extra=SETUP_BODY,
             summary="store a setup (a new version when the name exists)")
async def create_setup(request: Request, name: str | None = NameQuery) -> dict:
    return await _save(request, name)


@router.get("/setups/{name}", summary="a setup's latest version")
def get_setup(request: Request, name: str = NamePath) -> dict:
    return _store(request).setup(check_slug(name))


@router.put("/setups/{name}", openapi_extra=SETUP_BODY,
            summary="a new version of a setup (created when new)")
async def put_setup(request: Request, name: str = NamePath) -> dict:
    return await _save(request, check_slug(name))


@router.delete("/setups/{name}", status_code=204,
               summary="remove a setup from the list (its versions stay for the runs)")
def delete_setup(request: Request, name: str = NamePath):
    _store(request).delete_setup(check_slug(name))


@router.get("/setups/{name}/versions/{version}", summary="one version of a setup")
def get_setup_version(request: Request,
                      version: Annotated[int, Path(ge=1, le=2**62, description="its number")],
                      name: str = NamePath) -> dict:
    return _store(request).setup(check_slug(name), version)


@router.get("/setups/{name}/symbols",
            summary="the symbol table a run of the setup would have (hil vars)")
def setup_symbols(request: Request, name: str = NamePath) -> dict:
    setup = setup_from_dict(_store(request).setup(check_slug(name))["setup"])
    loop = Loop(build_parts("setup.lockstep", {"setup": setup.to_dict()}),
                LoopConfig(ring_capacity=2, capture_rows=1))
    try:
        return json.loads(loop.table.to_json())
    finally:
        loop.close(unlink=True)


@router.get("/schema/setup", summary="the setup file's JSON Schema (hil schema)")
def schema() -> dict:
    return setup_schema()
