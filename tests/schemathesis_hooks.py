"""schemathesis hooks for tests/test_service_fuzz.py (SCHEMATHESIS_HOOKS=schemathesis_hooks):
a setup's TOML text (`application/toml`, a string in the OpenAPI document) sent as it is, and
every generated start of a run aimed at the setup the test stored, so that the fuzzing reaches
the loop instead of stopping at 404."""

import schemathesis

STORED_SETUP = "fuzz-jpd"


@schemathesis.serializer("application/toml")
def toml_text(ctx, value):
    return value.encode() if isinstance(value, str) else str(value).encode()


@schemathesis.hook
def map_body(ctx, body):
    op = ctx.operation
    if op is not None and op.method.upper() == "POST" and op.path == "/api/runs" \
            and isinstance(body, dict):
        body["setup"] = STORED_SETUP
    return body
