// Sessions: a vehicle's fixes and posterior on the map, live over server-sent events
// (the session's history first, then its feed), NIS against the gate; a replay of a
// held-out query traversal through a new session.
"use strict";
(function () {
  const { api, el, esc, fmt } = credloc;
  const ELLIPSE_LEVEL = 0.95;
  const state = { map: null, tracks: null, id: null, entries: [], source: null, gate: null, layers: null, stop: false, plot: null };
  credloc.state = state;

  function accepted(e) { return e.accepted; }

  function render() {
    const layers = state.layers;
    layers.clearLayers();
    const fixes = state.entries.filter((e) => e.fix_position);
    for (const e of fixes) {
      const p = credloc.ll(e.fix_position.x, e.fix_position.y);
      L.circleMarker(p, { radius: 3, weight: 1, color: accepted(e) ? "#1f6feb" : "#d1242f", fillOpacity: accepted(e) ? 0.5 : 0.9,
        className: accepted(e) ? "cl-fix-accepted" : "cl-fix-rejected" }).bindTooltip(`${esc(e.status)} · NIS ${fmt(e.nis)}`).addTo(layers);
    }
    const means = state.entries.filter((e) => e.posterior).map((e) => credloc.ll(e.posterior.mean.x, e.posterior.mean.y));
    if (means.length) L.polyline(means, { color: "#111", weight: 2, className: "cl-posterior", smoothFactor: 0 }).addTo(layers);
    const last = [...state.entries].reverse().find((e) => e.posterior);
    if (last) {
      const c = last.posterior.covariance;
      const cov = [[c[0][0], c[0][1]], [c[1][0], c[1][1]]]; // the position block of the 5x5
      const ring = credloc.ellipse(last.posterior.mean.x, last.posterior.mean.y, cov, ELLIPSE_LEVEL).map(([x, y]) => credloc.ll(x, y));
      L.polygon(ring, { color: "#8250df", weight: 2, fillOpacity: 0.1, smoothFactor: 0, noClip: true, className: "cl-post-ellipse" })
        .bindTooltip(`posterior credible ellipse (${ELLIPSE_LEVEL}, position covariance)`).addTo(layers);
      credloc.latest = { revision: last.revision, mean: last.posterior.mean, covariance: cov };
      showLatest(last);
    }
    credloc.rendered = { points: fixes.length, means: means.length, revision: state.entries.length ? state.entries[state.entries.length - 1].revision : 0 };
    plotNis();
  }

  function showLatest(e) {
    const m = e.posterior.mean;
    el("latest").innerHTML = [["revision", e.revision], ["status", esc(e.status)], ["time", `${fmt(e.timestamp, 2)} s`],
      ["posterior", `${fmt(m.x)}, ${fmt(m.y)} m · heading ${fmt(m.heading, 2)} rad · ${fmt(m.speed, 1)} m/s`],
      ["NIS", `${fmt(e.nis)} (gate ${fmt(state.gate)})`],
      ["updates", `${state.entries.length} · ${state.entries.filter((x) => x.status === "rejected").length} rejected`]]
      .map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  }

  function plotNis() {
    const rows = state.entries.filter((e) => e.nis !== null && e.nis !== undefined);
    const xs = rows.map((e) => e.timestamp);
    const data = [xs, rows.map((e) => e.nis), rows.map(() => state.gate), rows.map((e) => (e.status === "rejected" ? e.nis : null))];
    if (!state.plot) {
      state.plot = credloc.plot(el("nis-plot"), { height: 200, scales: { x: { time: false }, y: { distr: 3 } },
        series: [{ label: "t (s)" }, { label: "NIS", stroke: "#1f6feb", width: 1.5 }, { label: "chi-square gate", stroke: "#d1242f", dash: [6, 4], width: 1.5 },
          { label: "rejected", stroke: "#d1242f", width: 0, points: { show: true, size: 7, fill: "#d1242f" } }],
        axes: [{ label: "time (s)" }, { label: "NIS (log)" }] }, data);
    } else state.plot.setData(data);
    credloc.nisData = data;
  }

  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; render(); });
  }

  function add(e) {
    if (state.entries.length && e.revision <= state.entries[state.entries.length - 1].revision) return;
    state.entries.push(e);
    if (e.chi2_threshold !== undefined && e.chi2_threshold !== null) state.gate = e.chi2_threshold;
    schedule();
  }

  async function watch(id) {
    if (state.source) state.source.close();
    state.id = id; state.entries = []; state.gate = null;
    credloc.message(el("error"), "");
    el("session-id").value = id;
    const s = await api.get("/v1/sessions/{session_id}", { params: { session_id: id } });
    el("title").textContent = `${s.vehicle_id} · ${s.filter} · ${id.slice(0, 8)}`;
    if (s.last && s.last.update) state.gate = s.last.update.chi2_threshold;
    const h = await api.get("/v1/sessions/{session_id}/history", { params: { session_id: id } });
    for (const e of h.entries) add(e);
    render();
    const after = state.entries.length ? state.entries[state.entries.length - 1].revision : 0;
    const url = api.url("/v1/sessions/{session_id}/events", { session_id: id }) + `?after_revision=${after}`;
    const source = (state.source = new EventSource(url));
    source.addEventListener("update", (msg) => add(credloc.api.event("/v1/sessions/{session_id}/events", JSON.parse(msg.data))));
    source.addEventListener("error", () => { if (source.readyState === EventSource.CLOSED) credloc.message(el("error"), "the live feed closed"); });
    credloc.watching = id;
  }

  async function listSessions() {
    if (!api.token()) { credloc.message(el("list-msg"), "Listing every session needs the admin token (header); replay or watch one by id.", "info"); return; }
    try {
      const r = await api.get("/v1/sessions", { admin: true });
      credloc.message(el("list-msg"), r.sessions.length ? "" : "no live sessions", "info");
      el("sessions").innerHTML = "<tr><th>vehicle</th><th>filter</th><th class='num'>frames</th><th>updated</th></tr>" +
        r.sessions.map((s) => `<tr data-id="${esc(s.id)}" class="${s.id === state.id ? "sel" : ""}"><td>${esc(s.vehicle_id)}</td><td>${esc(s.filter)}</td>
          <td class="num">${s.n_frames}</td><td>${new Date(s.updated_at * 1000).toLocaleTimeString()}</td></tr>`).join("");
    } catch (err) { credloc.message(el("list-msg"), `session list refused: ${err.message}`); }
  }

  async function replay() {
    const name = el("replay-traversal").value;
    const t = state.tracks.traversals.find((x) => x.name === name);
    const s = await api.post("/v1/sessions", { body: { vehicle_id: `replay-${name}`, filter: el("replay-filter").value } });
    await watch(s.id);
    state.stop = false;
    el("replay").disabled = true; el("stop").disabled = false;
    const image = (i) => fetch(api.url("/v1/map/traversals/{traversal}/images/{image_id}", { traversal: name, image_id: t.image_id[i] })).then((r) => r.blob());
    let next = image(0);
    const t0 = performance.now();
    for (let i = 0; i < t.image_id.length && !state.stop && state.id === s.id; i++) {
      const blob = await next;
      if (i + 1 < t.image_id.length) next = image(i + 1);
      const form = new FormData();
      form.append("image", blob, t.image_id[i]);
      form.append("timestamp", String(t.timestamp[i]));
      try {
        await api.post("/v1/sessions/{session_id}/frames", { params: { session_id: s.id }, form });
      } catch (err) { credloc.message(el("error"), `frame ${i}: ${err.message}`); }
      el("replay-status").textContent = `${name}: ${i + 1} / ${t.image_id.length} frames · ${((i + 1) / ((performance.now() - t0) / 1000)).toFixed(1)} frames/s`;
      credloc.replayed = i + 1;
    }
    el("replay").disabled = false; el("stop").disabled = true;
    listSessions();
  }

  async function init() {
    credloc.header("sessions");
    state.map = credloc.makeMap(el("map"));
    state.tracks = await api.get("/v1/map/tracks");
    const drawn = credloc.drawTracks(state.map, state.tracks);
    if (drawn.bounds.isValid()) state.map.fitBounds(drawn.bounds, { padding: [20, 20] });
    el("legend").innerHTML = drawn.legend + '<span><i style="background:#1f6feb"></i>fix (fused)</span><span><i style="background:#d1242f"></i>fix (rejected)</span>' +
      `<span><i style="background:#111"></i>posterior mean</span><span><i style="background:#8250df"></i>credible ellipse ${ELLIPSE_LEVEL}</span>`;
    state.layers = L.layerGroup().addTo(state.map);
    const queries = state.tracks.traversals.filter((t) => t.role === "query");
    el("replay-traversal").innerHTML = queries.map((t) => `<option>${esc(t.name)}</option>`).join("");
    el("replay").disabled = !queries.length;
    el("replay").addEventListener("click", () => replay().catch((err) => credloc.message(el("error"), err.message)));
    el("stop").addEventListener("click", () => { state.stop = true; });
    el("watch").addEventListener("click", () => watch(el("session-id").value.trim()).catch((err) => credloc.message(el("error"), err.message)));
    el("sessions").addEventListener("click", (e) => { const tr = e.target.closest("tr[data-id]"); if (tr) watch(tr.dataset.id).catch((err) => credloc.message(el("error"), err.message)); });
    el("admin-token").addEventListener("change", listSessions);
    await listSessions();
    const id = new URLSearchParams(location.search).get("session");
    if (id) await watch(id);
    credloc.sessionsReady = true;
  }

  document.addEventListener("DOMContentLoaded", () => init().catch((err) => credloc.message(el("error"), err.message)));
})();
