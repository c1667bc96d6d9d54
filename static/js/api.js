/* HTTP client: the access token, the REST calls and their error messages, and `send(name,
 * body)`, the one way the page runs a command: its method and route come from the command
 * table generated from the server's (protocol.js), never spelled here. */
import { COMMANDS } from "./protocol.js";
import { S } from "./state.js";
import { $ } from "./dom.js";

/** Reads that are not commands (no lease, not rate limited as commands). */
export const READS = Object.freeze({
  info: "/api/info",
  config: "/api/config",
  telemetry: "/api/telemetry",
});

export { readToken } from "./state.js";

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

export function errorMessage(status, data, statusText) {
  const d = data && data.detail;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) {
    return d.map((e) => {
      const loc = Array.isArray(e.loc) ? e.loc.filter((x) => x !== "body").join(".") : "";
      return (loc ? loc + ": " : "") + (e.msg || JSON.stringify(e));
    }).join("; ");
  }
  return `HTTP ${status}${statusText ? " " + statusText : ""}`;
}

/** One JSON request with the token and this page's client id; throws ApiError. */
export async function request(method, path, body) {
  const headers = { "X-Client-Id": S.clientId };
  if (S.token) headers.Authorization = "Bearer " + S.token;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let res;
  try {
    res = await fetch(path, {
      method, headers, cache: "no-store",
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (e) {
    throw new ApiError(0, "console not reachable (" + e.message + ")");
  }
  let data = null;
  try { data = await res.json(); } catch (_) { data = null; }
  if (!res.ok) {
    const msg = errorMessage(res.status, data, res.statusText);
    if (res.status === 401 || res.status === 403) showAuthProblem(res.status, msg);
    throw new ApiError(res.status, msg);
  }
  return data;
}

/** A read (GET) of one of READS, with an optional query string. */
export function get(name, query = "") {
  const path = READS[name];
  if (!path) throw new Error(`unknown read ${JSON.stringify(name)}`);
  return request("GET", path + query);
}

/** The route of command `name` with its {placeholders} filled from `body`, and the body
 * without them (undefined when nothing is left of it). */
export function route(name, body) {
  const spec = COMMANDS[name];
  if (!spec) throw new Error(`unknown command ${JSON.stringify(name)}`);
  let rest = body;
  const path = spec.path.replace(/\{(\w+)\}/g, (_, key) => {
    if (!body || body[key] === undefined) throw new Error(`${name}: missing ${key}`);
    const value = body[key];
    rest = { ...rest };
    delete rest[key];
    return encodeURIComponent(String(value));
  });
  if (rest && rest !== body && Object.keys(rest).length === 0) rest = undefined;
  if (spec.method === "GET") rest = undefined;
  return { method: spec.method, path, body: rest };
}

/** Run command `name` (a key of COMMANDS) with `body`; throws ApiError when refused and
 * Error on an unknown name. */
export function send(name, body) {
  const r = route(name, body);
  return request(r.method, r.path, r.body);
}

export function showAuthProblem(status, msg) {
  let text;
  if (status === 401 || !S.token) {
    text = "No access token. Open the link printed by the console (http://…/?token=…) " +
           "or paste the token here.";
  } else {
    text = "Access token rejected (" + msg + "). Open the link printed by the console " +
           "or paste the right token.";
  }
  S.authProblem = text;
  $("auth-message").textContent = text;
  $("auth-banner").hidden = false;
}

export function hideAuthProblem() {
  S.authProblem = null;
  $("auth-banner").hidden = true;
}

export function showError(text) {
  const when = new Date().toLocaleTimeString();
  S.lastError = text;
  $("last-error-text").textContent = `${when} — ${text}`;
  $("last-error-text").title = text;
  $("last-error").hidden = false;
}
