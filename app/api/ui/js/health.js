// Health: readiness, what is served, request rates and stage latencies (the /metrics numbers).
"use strict";
(function () {
  const { api, el, esc, fmt } = credloc;
  const POLL_MS = 5000;
  const history = { t: [], rate: [], localize: [] };
  let last = null, plot = null;

  function total(summary, route) {
    return summary.requests.filter((r) => route === null || r.route === route).reduce((a, r) => a + r.count, 0);
  }

  async function readiness() {
    let ready;
    try { ready = await api.get("/readyz"); } catch (err) { ready = null; credloc.message(el("error"), `not ready: ${err.message}`); }
    if (ready) {
      credloc.message(el("error"), "");
      el("ready").innerHTML = [["status", `<span class="badge ${ready.status === "ready" ? "ok" : "bad"}">${esc(ready.status)}</span>`],
        ["map loaded", ready.map ? "yes" : "no"], ["map version", esc(ready.map_version || "none")],
        ["error models", esc(ready.error_models || "none")],
        ["session store", `<span class="${ready.session_store === "ok" ? "ok" : "bad"}">${esc(ready.session_store)}</span>`]]
        .map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
    }
  }

  async function served() {
    const m = await api.get("/v1/map");
    const rows = [["map", esc(m.name)], ["built", esc(m.created_at || "–")],
      ["feature preset", esc(m.feature_preset)], ["map version", esc(m.map_version || "none")],
      ["error models", esc(m.error_model_version || "none")],
      ["served traversals", esc(m.served_traversals.join(", "))],
      ["traversals", m.traversals.map((t) => `${esc(t.name)} <span class="muted">${esc(t.condition)} · ${esc(t.role)} · ${t.n_images}</span>`).join("<br>")]];
    el("served").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  }

  function tables(s) {
    const ms = (v) => (v === null ? "–" : fmt(1000 * v, 1));
    el("stages").innerHTML = "<tr><th>stage</th><th class='num'>count</th><th class='num'>mean ms</th><th class='num'>p50 ms</th><th class='num'>p95 ms</th></tr>" +
      s.stage_latency.map((h) => `<tr><td><i style="display:inline-block;width:10px;height:10px;background:${credloc.stageColours[h.name] || "#999"}"></i> ${esc(h.name)}</td>
        <td class="num">${h.count}</td><td class="num">${h.count ? fmt((1000 * h.sum_seconds) / h.count, 1) : "–"}</td><td class="num">${ms(h.p50_seconds)}</td><td class="num">${ms(h.p95_seconds)}</td></tr>`).join("");
    el("routes").innerHTML = "<tr><th>route</th><th class='num'>requests</th><th class='num'>p50 ms</th><th class='num'>p95 ms</th></tr>" +
      s.request_latency.map((h) => `<tr><td>${esc(h.name)}</td><td class="num">${h.count}</td><td class="num">${ms(h.p50_seconds)}</td><td class="num">${ms(h.p95_seconds)}</td></tr>`).join("") +
      `<tr><td>localizations</td><td class="num" colspan="3">${Object.entries(s.localizations).map(([k, v]) => `${esc(k)} ${v}`).join(" · ") || "none yet"}</td></tr>
       <tr><td>live sessions</td><td class="num" colspan="3">${s.live_sessions ?? "–"}</td></tr>`;
  }

  async function poll() {
    const s = await api.get("/v1/metrics/summary");
    tables(s);
    const now = s.uptime_seconds;
    if (last) {
      const dt = Math.max(now - last.uptime_seconds, 1e-3);
      history.t.push(Date.now() / 1000);
      history.rate.push((total(s, null) - total(last, null)) / dt);
      history.localize.push((total(s, "/v1/localize") - total(last, "/v1/localize")) / dt);
      if (history.t.length > 180) for (const k of Object.keys(history)) history[k].shift();
      const data = [history.t, history.rate, history.localize];
      if (!plot) {
        plot = credloc.plot(el("rate-plot"), { height: 200, series: [{}, { label: "all routes (req/s)", stroke: "#1f6feb", width: 2 },
          { label: "localize (req/s)", stroke: "#bf3989", width: 2 }], axes: [{}, { label: "req/s" }] }, data);
        credloc.ratePlot = plot;
      } else plot.setData(data);
    }
    last = s;
  }

  document.addEventListener("DOMContentLoaded", async () => {
    credloc.header("health");
    try {
      await Promise.all([readiness(), served(), poll()]);
    } catch (err) { credloc.message(el("error"), err.message); }
    credloc.healthShown = true;
    setInterval(() => { readiness(); poll().catch((err) => credloc.message(el("error"), err.message)); }, POLL_MS);
  });
})();
