// The service's HTTP API (docs/service.md) for the page: the bearer token of this tab
// (sessionStorage, never in a URL), JSON calls that give the service's own error text, and
// the watch on the link to the service.

const TOKEN_KEY = "hil.token";
export const WATCH_PERIOD_MS = 250;  // with WATCH_TIMEOUT_MS: a lost link shown within 1 s
export const WATCH_TIMEOUT_MS = 600;

export function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, body) {
    super(describe(status, body));
    this.status = status;
    this.body = body;
  }
}

// The service's refusal as one line: its detail, or each `{field, reason}` of a 422.
function describe(status, body) {
  if (body && Array.isArray(body.errors) && body.errors.length) {
    return body.errors.map((e) => `${e.field}: ${e.reason}`).join("; ");
  }
  if (body && typeof body.detail === "string") return `${status}: ${body.detail}`;
  if (body && Array.isArray(body.detail)) {
    return body.detail.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  }
  return `HTTP ${status}`;
}

// One call; auth false sends no token even when the tab has one.
export async function call(method, path, body = undefined,
                           { timeoutMs = 10000, auth = true } = {}) {
  const headers = {};
  const t = token();
  if (t && auth) headers.authorization = `Bearer ${t}`;
  if (body !== undefined) headers["content-type"] = "application/json";
  const response = await fetch(path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
    signal: AbortSignal.timeout(timeoutMs), cache: "no-store",
  });
  const text = await response.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = { detail: text }; }
  }
  if (!response.ok) throw new ApiError(response.status, data);
  return data;
}

export const get = (path) => call("GET", path);
export const post = (path, body) => call("POST", path, body);
export const put = (path, body) => call("PUT", path, body);

// Polls /api/health every WATCH_PERIOD_MS, each try given WATCH_TIMEOUT_MS: `onChange(up,
// health)` on every answer and on every failure, so a service that went away, or a link
// that hangs, is shown within a second.
export function watchHealth(onChange) {
  let busy = false;
  const once = async () => {
    if (busy) return;
    busy = true;
    try {
      // no token: health is always open, and a wrong token would be refused there too
      const health = await call("GET", "/api/health", undefined,
                                { timeoutMs: WATCH_TIMEOUT_MS, auth: false });
      onChange(true, health);
    } catch {
      onChange(false, null);
    } finally {
      busy = false;
    }
  };
  once();
  return setInterval(once, WATCH_PERIOD_MS);
}
