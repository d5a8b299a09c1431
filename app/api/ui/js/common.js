// credloc console: what every page shares (API client, header, map frame, regions).
// Plain ES2020, no build step. Every number drawn comes from the API's replies.
"use strict";

const credloc = (window.credloc = window.credloc || {});

// ---- API client ---------------------------------------------------------------------
// Every call names its route template (as in the OpenAPI schema) and its parameters,
// so tests can check each route the console uses and, with window.__credlocAudit set,
// every JSON field it reads (a recording Proxy) against the schema.
class ApiError extends Error {
  constructor(status, body) {
    const err = body && body.error ? body.error : null;
    super(err ? `${status} ${err.code}: ${err.message}` : `HTTP ${status}`);
    this.status = status;
    this.code = err ? err.code : null;
  }
}

function fillTemplate(template, params) {
  return template.replace(/\{(\w+)\}/g, (_, k) => encodeURIComponent(params[k]));
}

function recorded(value, path, sink) {
  if (value === null || typeof value !== "object") return value;
  return new Proxy(value, {
    get(target, key, receiver) {
      const v = Reflect.get(target, key, receiver);
      if (typeof key === "symbol" || key === "then" || key === "toJSON") return v; // promise / JSON machinery
      const isIndex = Array.isArray(target) && /^\d+$/.test(key);
      if (Array.isArray(target) && !isIndex) return v; // length, map, ...
      const p = path.concat([isIndex ? "[]" : key]);
      sink.add(JSON.stringify(p));
      return recorded(v, p, sink);
    },
  });
}

function audited(method, template, status, data) {
  const audit = window.__credlocAudit;
  if (!audit) return data;
  const key = `${method} ${template} ${status}`;
  audit[key] = audit[key] || new Set();
  return recorded(data, [], audit[key]);
}

function adminToken() {
  return sessionStorage.getItem("credloc-admin-token") || "";
}

async function request(method, template, { params = {}, query = null, body = null, admin = false, form = null } = {}) {
  let url = fillTemplate(template, params);
  if (query) url += "?" + new URLSearchParams(query).toString();
  const headers = {};
  if (admin && adminToken()) headers.Authorization = `Bearer ${adminToken()}`;
  let payload = null;
  if (form) payload = form;
  else if (body !== null) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const res = await fetch(url, { method, headers, body: payload });
  const type = res.headers.get("content-type") || "";
  const data = type.includes("application/json") ? await res.json() : null;
  const view = audited(method, template, res.status, data);
  if (!res.ok) throw new ApiError(res.status, data);
  return view;
}

credloc.api = {
  event: (template, data) => audited("GET", template, 200, data), // a server-sent event's JSON
  get: (t, o) => request("GET", t, o),
  post: (t, o) => request("POST", t, o),
  del: (t, o) => request("DELETE", t, o),
  url: fillTemplate,
  token: adminToken,
  ApiError,
};

// ---- page chrome --------------------------------------------------------------------
const PAGES = [
  ["localize", "/ui", "Localize"],
  ["sessions", "/ui/sessions.html", "Sessions"],
  ["models", "/ui/models.html", "Error models"],
  ["health", "/ui/health.html", "Health"],
];

credloc.header = function (here) {
  const top = document.createElement("header");
  top.className = "top";
  const links = PAGES.map(([id, href, label]) => `<a href="${href}" class="${id === here ? "here" : ""}">${label}</a>`).join("");
  top.innerHTML = `<span class="brand">credloc</span><nav>${links}</nav>
    <form class="token"><label title="kept in this tab only (sessionStorage)">admin token
      <input id="admin-token" type="password" autocomplete="off" placeholder="for admin actions"></label></form>`;
  document.body.prepend(top);
  top.querySelector("form").addEventListener("submit", (e) => e.preventDefault());
  const input = top.querySelector("#admin-token");
  input.value = adminToken();
  input.addEventListener("change", () => sessionStorage.setItem("credloc-admin-token", input.value.trim()));
};

credloc.el = (id) => document.getElementById(id);
credloc.esc = (s) => String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
credloc.fmt = (v, digits = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));
credloc.pct = (v, digits = 1) => (v === null || v === undefined ? "–" : (100 * v).toFixed(digits) + " %");
credloc.message = function (el, text, kind = "error") {
  el.innerHTML = text ? `<div class="msg ${kind}">${credloc.esc(text)}</div>` : "";
};

// ---- the map frame (metres) -----------------------------------------------------------
// L.CRS.Simple: one unit = one metre, latLng = [y, x] (y north, x east).
credloc.ll = (x, y) => L.latLng(y, x);
// SVG presentation attributes take no CSS variables: literal colours
credloc.LEVEL_COLOURS = ["#1f6feb", "#8250df", "#bf3989"]; // first, second, third level
credloc.COV_COLOUR = "#d1242f";
credloc.HDR_COLOUR = "#0a7f6f";
credloc.CONDITION_COLOURS = { sunny: "#d4a72c", day: "#d4a72c", night: "#3b4d7a", snow: "#7aa6c2", rain: "#5b8a72" };

credloc.makeMap = function (el) {
  const map = L.map(el, { crs: L.CRS.Simple, minZoom: -6, maxZoom: 9, zoomSnap: 0.25, attributionControl: false,
    zoomAnimation: false, fadeAnimation: false, markerZoomAnimation: false });
  map.setView([0, 0], 0);
  L.control.scale({ imperial: false, metric: true }).addTo(map);
  return map;
};

credloc.drawTracks = function (map, tracks, roles = ["database"]) {
  const group = L.layerGroup().addTo(map);
  const bounds = L.latLngBounds([]);
  const legend = [];
  for (const t of tracks.traversals) {
    if (!roles.includes(t.role)) continue;
    const pts = t.x.map((x, i) => credloc.ll(x, t.y[i]));
    const colour = credloc.CONDITION_COLOURS[t.condition] || "#8c959f";
    L.polyline(pts, { color: colour, weight: 2, opacity: 0.35, className: "cl-track", interactive: false }).addTo(group);
    pts.forEach((p) => bounds.extend(p));
    legend.push(`<span><i style="background:${colour}"></i>${credloc.esc(t.name)}</span>`);
  }
  return { group, bounds, legend: legend.join("") };
};

// chi-square(2) quantile: the covariance ellipse holding c of a 2-D Gaussian
credloc.chi2_2 = (c) => -2 * Math.log(1 - c);

// vertices (map frame) of {p : (p - centre)^T cov^-1 (p - centre) = chi2_2(level)}
credloc.ellipse = function (cx, cy, cov, level, n = 96) {
  const [[a, b], [, d]] = cov;
  const tr = a + d, det = a * d - b * b;
  const l1 = tr / 2 + Math.sqrt(Math.max(tr * tr / 4 - det, 0));
  const l2 = Math.max(tr - l1, 0);
  const theta = Math.abs(b) < 1e-15 ? (a >= d ? 0 : Math.PI / 2) : Math.atan2(l1 - a, b);
  const k = Math.sqrt(credloc.chi2_2(level));
  const out = [];
  for (let i = 0; i < n; i++) {
    const t = (2 * Math.PI * i) / n;
    const u = k * Math.sqrt(l1) * Math.cos(t), v = k * Math.sqrt(l2) * Math.sin(t);
    out.push([cx + u * Math.cos(theta) - v * Math.sin(theta), cy + u * Math.sin(theta) + v * Math.cos(theta)]);
  }
  return out;
};

// log density of the error mixture at delta = fix - p (the reply's components)
function mixtureLogpdf(comps) {
  const pre = comps.map((c) => {
    const [[a, b], [, d]] = c.covariance;
    const det = a * d - b * b;
    return { w: Math.log(c.weight), mx: c.mean[0], my: c.mean[1], ia: d / det, ib: -b / det, id: a / det,
             norm: -Math.log(2 * Math.PI) - 0.5 * Math.log(det), det, a, d };
  });
  const f = (dx, dy) => {
    let m = -Infinity; const terms = [];
    for (const c of pre) {
      const ex = dx - c.mx, ey = dy - c.my;
      const q = c.ia * ex * ex + 2 * c.ib * ex * ey + c.id * ey * ey;
      const t = c.w + c.norm - 0.5 * q;
      terms.push(t); if (t > m) m = t;
    }
    let s = 0; for (const t of terms) s += Math.exp(t - m);
    return m + Math.log(s);
  };
  return { f, pre };
}
credloc.mixtureLogpdf = (comps) => mixtureLogpdf(comps).f;

// Contours {p : log p(fix - p) = t} of the highest-density region at each threshold t
// (the reply's gmm_model.hdr_log_thresholds), by marching squares on a grid over the
// region's bounding box: p >= t needs some w_k N_k >= t / K, an ellipse per component.
credloc.hdrContours = function (fix, comps, threshold, n = 181) {
  const { f, pre } = mixtureLogpdf(comps);
  const K = comps.length;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const c of pre) {
    const r2 = 2 * (c.w + c.norm - (threshold - Math.log(K)));
    if (!(r2 > 0)) continue;
    const r = Math.sqrt(r2);
    const hx = r * Math.sqrt(c.a), hy = r * Math.sqrt(c.d);
    const cx = fix.x - c.mx, cy = fix.y - c.my; // p = fix - delta
    x0 = Math.min(x0, cx - hx); x1 = Math.max(x1, cx + hx); y0 = Math.min(y0, cy - hy); y1 = Math.max(y1, cy + hy);
  }
  if (!Number.isFinite(x0)) return { segments: [], cell: 0 };
  const padx = 0.02 * (x1 - x0) + 1e-6, pady = 0.02 * (y1 - y0) + 1e-6;
  x0 -= padx; x1 += padx; y0 -= pady; y1 += pady;
  const hx = (x1 - x0) / (n - 1), hy = (y1 - y0) / (n - 1);
  const g = new Float64Array(n * n);
  for (let j = 0; j < n; j++) for (let i = 0; i < n; i++) g[j * n + i] = f(fix.x - (x0 + i * hx), fix.y - (y0 + j * hy)) - threshold;
  const segments = [];
  const P = (i, j) => [x0 + i * hx, y0 + j * hy];
  const lerp = (pa, pb, va, vb) => { const s = va / (va - vb); return [pa[0] + s * (pb[0] - pa[0]), pa[1] + s * (pb[1] - pa[1])]; };
  for (let j = 0; j < n - 1; j++) {
    for (let i = 0; i < n - 1; i++) {
      const v = [g[j * n + i], g[j * n + i + 1], g[(j + 1) * n + i + 1], g[(j + 1) * n + i]];
      const p = [P(i, j), P(i + 1, j), P(i + 1, j + 1), P(i, j + 1)];
      const cuts = [];
      for (let e = 0; e < 4; e++) {
        const a = e, b = (e + 1) % 4;
        if ((v[a] >= 0) !== (v[b] >= 0)) cuts.push(lerp(p[a], p[b], v[a], v[b]));
      }
      if (cuts.length === 2) segments.push(cuts);
      else if (cuts.length === 4) { segments.push([cuts[0], cuts[1]]); segments.push([cuts[2], cuts[3]]); }
    }
  }
  return { segments, cell: Math.max(hx, hy) };
};

// ---- plots ----------------------------------------------------------------------------
credloc.plot = function (el, opts, data) {
  const width = Math.max(240, Math.floor(el.clientWidth || el.parentElement.clientWidth || 320));
  return new uPlot({ width, height: opts.height || 200, ...opts }, data, el);
};

credloc.stageColours = { decode: "#8c959f", extract: "#1f6feb", retrieve: "#8250df", match: "#bf3989",
  verify: "#d1242f", uncertainty: "#0a7f6f", filter: "#9a6700", read: "#57606a" };
