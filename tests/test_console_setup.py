"""The console's setup form (web/setup_form.js), built from the service's JSON Schema of a
setup, in headless Chromium against a real `hil serve --rig lockstep`: every leaf of the
schema has a control at its field path; the form saved unchanged stores the same setup; the
service's refusals (a shape error, a nested matrix, a target out of reach) show at their
fields. Fixtures and helpers: tests/console_browser.py."""

import console_browser as cb
import pytest
from console_browser import TOML, allow_refusals, open_console, screenshots, wait_js
from service_process import ROOT

browser, page, service = cb.browser, cb.page, cb.service  # the shared fixtures
SWITCHES = "#setup-form legend input[type=checkbox]:not(:checked)"


def schema_leaves(schema: dict) -> list[str]:
    """Every leaf's field path (`controller.K`, `phases[0].left`): what is not a table with
    properties nor a list of tables; a list's items as its first one, [0]."""
    defs = schema["$defs"]

    def resolve(node):
        return defs[node["$ref"].rsplit("/", 1)[1]] if "$ref" in node else node

    def walk(node, path):
        node = resolve(node)
        others = [resolve(m) for m in node.get("anyOf", ()) if m.get("type") != "null"]
        if len(others) == 1 and "enum" not in node:
            node = others[0]
        elif others:
            yield path  # a union of shapes (M, K, B): one leaf
            return
        items = resolve(node.get("items", {}))
        if node.get("type") == "object" and "properties" in node:
            for key, sub in node["properties"].items():
                yield from walk(sub, f"{path}.{key}" if path else key)
        elif node.get("type") == "array" and "properties" in items:
            yield from walk(items, f"{path}[0]")
        else:
            yield path

    return list(walk(schema, ""))


def open_form(page, service):
    open_console(page, service)
    wait_js(page, "window.hilConsole.editor "
                  "&& document.querySelector('#setup-form [data-path=\"controller.kind\"]')")


def error_at(page, field: str) -> str:
    """The error text shown at `field`'s own element (waits for one)."""
    selector = f'#setup-form .field-error[data-field="{field}"]'
    wait_js(page, f"(document.querySelector('{selector}') || {{}}).textContent")
    span = page.locator(selector)
    assert span.is_visible()
    # shown inside the element of that very field, which is marked invalid
    holder = span.locator("xpath=ancestor::*[@data-path][1]")
    assert holder.get_attribute("data-path") == field
    assert "invalid" in holder.get_attribute("class")
    return span.text_content()


def test_every_leaf_of_the_schema_has_a_control(page, service):
    schema = service.http.get("/api/schema/setup").json()
    leaves = schema_leaves(schema)
    assert {"controller.K", "controller.M", "phases[0].left", "obstacles[0].position",
            "coupling.k_p", "start.left", "plant.payload.stiffness", "arms.left.elbow",
            "expect.left.final_error_max_m", "estimation"} <= set(leaves)
    open_form(page, service)
    # the optional tables switched on and a first obstacle added: all their leaves show
    while page.locator(SWITCHES).count():
        page.locator(SWITCHES).first.check()
    page.click('[id="setup.obstacles.add"]')
    missing = [path for path in leaves if not page.locator(
        f'#setup-form [data-path="{path}"]').locator("input, select, textarea").count()]
    assert not missing, missing
    # a number shows its unit from the schema's description
    assert page.locator('#setup-form [data-path="controller.K"] > label').text_content() \
        == "K (N/m)"
    assert page.locator('#setup-form [data-path="period_s"] > label').text_content() \
        == "period_s (s)"


@pytest.mark.parametrize("example", ["three-part-straight-line", "obstacle-avoidance",
                                     "dual-arm-string"])
def test_the_form_saved_unchanged_is_the_same_setup(page, service, example):
    """Obstacles, the coupling, the payload, per-arm expectations: read into the form and
    saved from it, the same setup."""
    got = service.http.post("/api/setups", params={"name": example}, headers={
        **service.auth, **TOML}, content=(ROOT / "examples" / f"{example}.toml").read_bytes())
    assert got.status_code == 201, got.text
    open_form(page, service)
    page.select_option("#setup", example)
    wait_js(page, f"document.getElementById('setup-save-name').value === '{example}'")
    page.fill("#setup-save-name", f"{example}-copy")
    page.click("#setup-save")
    wait_js(page, f"document.getElementById('message').textContent"
                  f".startsWith('setup {example}-copy saved')")
    copy = service.http.get(f"/api/setups/{example}-copy").json()["setup"]
    assert copy == service.http.get(f"/api/setups/{example}").json()["setup"]
    # the run control offers it at once, chosen
    wait_js(page, f"document.getElementById('setup').value === '{example}-copy'")


def test_refusals_show_at_their_fields(page, service, tmp_path):
    open_form(page, service)
    # the edits below are of the line example's form (the tests before stored others)
    page.select_option("#setup", "line")
    wait_js(page, "document.getElementById('setup-save-name').value === 'line'")
    allow_refusals(page, 422, "/api/setups/line-edited")
    page.fill("#setup-save-name", "line-edited")
    # a nested matrix: K as a 2 x 2 matrix that is not symmetric (the second stage)
    page.select_option('[id="setup.controller.K"]', label="a 2 x 2 matrix [[a, b], [c, d]]")
    for cell, value in (("", "1430"), ("[0][1]", "200"), ("[1][0]", "0"), ("[1][1]", "1430")):
        page.fill(f'[id="setup.controller.K.value{cell}"]', value)
    page.click("#setup-save")
    assert "must be symmetric" in error_at(page, "controller.K")
    assert service.http.get("/api/setups/line-edited").status_code == 404
    # a pair with one number missing (the first stage: the shape)
    page.click("#setup-revert")
    page.fill('[id="setup.phases[1].left[1]"]', "")
    page.click("#setup-save")
    assert "must be a pair of numbers" in error_at(page, "phases[1].left")
    assert page.locator('#setup-form .field-error[data-field="controller.K"]').text_content() \
        == ""
    # a target out of the arm's reach (the physics stage)
    page.click("#setup-revert")
    page.fill('[id="setup.phases[0].right"]', "2.0")
    page.click("#setup-save")
    assert "out of reach" in error_at(page, "phases[0].right")
    # an observer cut-off above Nyquist, and the message names the refusal too
    page.click("#setup-revert")
    page.fill('[id="setup.observer.filter_hz"]', "900")
    page.click("#setup-save")
    assert "Nyquist" in error_at(page, "observer.filter_hz")
    assert "observer.filter_hz" in page.locator("#message").text_content()
    screenshots(page, tmp_path, "setup-form", '#setup-form [data-path="observer.filter_hz"]')
    assert service.http.get("/api/setups/line-edited").status_code == 404
