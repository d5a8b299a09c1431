// Localize: an image in, the fix and its regions on the map, drawn from the reply's numbers.
"use strict";
(function () {
  const { api, el, esc, fmt, pct } = credloc;
  // levels on the error models' fitted grid; ?levels=0.5,0.68,0.95 picks others
  const LEVELS = (new URLSearchParams(location.search).get("levels") || "0.68,0.95,0.997").split(",").map((c) => String(Number(c)));
  const COV_LEVEL = LEVELS.includes("0.95") ? 0.95 : Number(LEVELS[LEVELS.length - 1]);
  const colour = (c) => credloc.LEVEL_COLOURS[LEVELS.indexOf(c) % 3];
  const state = { map: null, tracks: null, result: null, queryUrl: null };
  credloc.state = state;

  async function init() {
    credloc.header("localize");
    state.map = credloc.makeMap(el("map"));
    const [info, tracks] = await Promise.all([api.get("/v1/map"), api.get("/v1/map/tracks")]);
    state.tracks = tracks;
    el("map-name").textContent = `${info.name} · error models ${info.error_model_version || "none"}`;
    const drawn = credloc.drawTracks(state.map, tracks);
    el("legend").innerHTML = drawn.legend + LEVELS.map((c) => `<span><i style="background:${colour(c)}"></i>bound ${c}</span>`).join("") +
      `<span><i style="background:${credloc.COV_COLOUR}"></i>covariance ellipse ${COV_LEVEL}</span><span><i style="background:${credloc.HDR_COLOUR}"></i>GMM HDR contours ${LEVELS.join(" / ")}</span>`;
    if (drawn.bounds.isValid()) state.map.fitBounds(drawn.bounds, { padding: [20, 20] });
    state.results = L.layerGroup().addTo(state.map);
    credloc.firstRenderMs = performance.now(); // navigation start -> tracks drawn
    wireInputs();
  }

  function wireInputs() {
    const drop = el("drop");
    el("file").addEventListener("change", (e) => e.target.files[0] && localize(e.target.files[0]));
    drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
    drop.addEventListener("dragleave", () => drop.classList.remove("over"));
    drop.addEventListener("drop", (e) => {
      e.preventDefault(); drop.classList.remove("over");
      if (e.dataTransfer.files[0]) localize(e.dataTransfer.files[0]);
    });
    const queries = state.tracks.traversals.filter((t) => t.role === "query" && t.image_id.length);
    el("sample").disabled = !queries.length;
    el("sample").addEventListener("click", async () => {
      const t = queries[Math.floor(Math.random() * queries.length)];
      const id = t.image_id[Math.floor(Math.random() * t.image_id.length)];
      const url = api.url("/v1/map/traversals/{traversal}/images/{image_id}", { traversal: t.name, image_id: id });
      const blob = await (await fetch(url)).blob();
      localize(new File([blob], `${t.name}/${id}`, { type: blob.type }));
    });
  }

  async function localize(file) {
    credloc.message(el("error"), "");
    if (state.queryUrl) URL.revokeObjectURL(state.queryUrl);
    state.queryUrl = URL.createObjectURL(file);
    const form = new FormData();
    form.append("image", file, file.name || "query");
    form.append("levels", LEVELS.join(","));
    form.append("matches", "true");
    let r;
    try {
      r = await api.post("/v1/localize", { form });
    } catch (err) {
      credloc.message(el("error"), `localize failed: ${err.message}`);
      return;
    }
    state.result = r;
    drawRegions(r);
    showFix(r, file.name);
    showTimings(r.timings_ms);
    drawMatches(r);
  }

  function drawRegions(r) {
    const map = state.map, layers = state.results;
    layers.clearLayers();
    const drawn = (credloc.drawn = { fix: null, bounds: {}, covariance: null, hdr: {} });
    if (r.status !== "ok") return;
    const fix = { x: r.position.x, y: r.position.y };
    drawn.fix = fix;
    const u = r.uncertainty;
    const centre = credloc.ll(fix.x, fix.y);
    let reach = 1;
    for (const c of LEVELS) {
      const radius = u.bounds_m[c];
      if (radius === null || radius === undefined) continue;
      L.circle(centre, { radius, color: colour(c), weight: 1.8, dashArray: "6 4", fill: false, className: `cl-bound cl-bound-${c.replace(".", "_")}` })
        .bindTooltip(`calibrated bound ${c}: ${fmt(radius)} m (error length)`).addTo(layers);
      drawn.bounds[c] = radius;
      reach = Math.max(reach, radius);
    }
    const cov = u.covariance;
    const ring = credloc.ellipse(fix.x, fix.y, cov, COV_LEVEL);
    for (const [x, y] of ring) reach = Math.max(reach, Math.hypot(x - fix.x, y - fix.y));
    L.polygon(ring.map(([x, y]) => credloc.ll(x, y)), { color: credloc.COV_COLOUR, weight: 2, fillOpacity: 0.06, smoothFactor: 0, className: "cl-cov" })
      .bindTooltip(`covariance ellipse (${u.model} model, ${COV_LEVEL} chi-square)`).addTo(layers);
    drawn.covariance = { matrix: cov, level: COV_LEVEL };
    const thresholds = u.gmm_model ? u.gmm_model.hdr_log_thresholds : null;
    if (u.gmm && thresholds) {
      for (const c of LEVELS) {
        const t = thresholds[c];
        if (t === null || t === undefined) continue;
        const { segments, cell } = credloc.hdrContours(fix, u.gmm, t);
        if (!segments.length) continue;
        for (const seg of segments) for (const [x, y] of seg) reach = Math.max(reach, Math.hypot(x - fix.x, y - fix.y));
        const parts = segments.map((s) => s.map(([x, y]) => credloc.ll(x, y)));
        const k = LEVELS.indexOf(c);
        L.polyline(parts, { color: credloc.HDR_COLOUR, weight: k === 0 ? 2.2 : 1.4, dashArray: k === 2 ? "4 3" : null,
          smoothFactor: 0, className: `cl-hdr cl-hdr-${c.replace(".", "_")}`, interactive: false }).addTo(layers);
        drawn.hdr[c] = { threshold: t, cell };
      }
    }
    L.circleMarker(centre, { radius: 4, color: "#111", weight: 2, fillColor: "#fff", fillOpacity: 1, className: "cl-fix" })
      .bindTooltip(`fix ${fmt(fix.x)}, ${fmt(fix.y)} m`).addTo(layers);
    const span = Math.min(reach * 1.3, 400);
    map.fitBounds(L.latLngBounds(credloc.ll(fix.x - span, fix.y - span), credloc.ll(fix.x + span, fix.y + span)));
  }

  function showFix(r, name) {
    const rows = [["image", esc(name)], ["status", r.status === "ok" ? '<span class="badge ok">ok</span>' : `<span class="badge bad">no fix</span> ${esc(r.reason)}`]];
    if (r.status === "ok") {
      const u = r.uncertainty;
      rows.push(["position", `${fmt(r.position.x)}, ${fmt(r.position.y)} m (map frame)`]);
      if (r.wgs84) rows.push(["WGS84", `${r.wgs84.lat.toFixed(7)}, ${r.wgs84.lon.toFixed(7)}`]);
      rows.push(["matched", `${esc(r.traversal)} / ${esc(r.image_id)} · heading ${fmt(r.heading, 3)} rad`]);
      const bin = r.n_kpm_bin;
      const hi = bin.n_kpm_range[1] === null ? "∞" : bin.n_kpm_range[1];
      rows.push(["n_kpm", `${r.n_kpm} inliers of ${r.n_putative} · bin ${bin.index} [${bin.n_kpm_range[0]}, ${hi})`]);
      rows.push(["bounds", LEVELS.map((c) => `${c}: ${fmt(u.bounds_m[c])} m`).join(" · ")]);
      rows.push(["model", `${esc(u.model)} summary · ${esc(r.error_model_version)}`]);
      if (u.insufficient_levels.length) rows.push(["insufficient", esc(u.insufficient_levels.join(", "))]);
    }
    if (r.support) rows.push(["support", `<span class="badge ${r.support.status === "supported" ? "ok" : "warn"}">${esc(r.support.status)}</span> ${esc(r.support.evidence ? r.support.evidence.summary : "")}`]);
    const cond = r.condition;
    if (cond.estimated) rows.push(["condition", `${esc(cond.estimated)} (${pct(cond.probabilities[cond.estimated], 0)})`]);
    el("fix").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  }

  function showTimings(t) {
    const stages = ["decode", "extract", "retrieve", "read", "match", "verify", "uncertainty"].filter((s) => t[s] !== undefined);
    const total = stages.reduce((a, s) => a + t[s], 0) || 1;
    el("timings").innerHTML = stages.map((s) => `<span title="${s} ${fmt(t[s], 1)} ms" style="width:${(100 * t[s]) / total}%;background:${credloc.stageColours[s]}"></span>`).join("");
    el("timings-legend").innerHTML = stages.map((s) => `<span><i style="background:${credloc.stageColours[s]}"></i>${s} ${fmt(t[s], 1)} ms</span>`).join("") +
      (t.total !== undefined ? `<span>total ${fmt(t.total, 1)} ms</span>` : "");
  }

  function loadImage(src) {
    return new Promise((resolve, reject) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => reject(new Error(`could not load ${src}`));
      img.src = src;
    });
  }

  async function drawMatches(r) {
    const canvas = el("matches"), ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    el("match-title").textContent = "";
    const query = await loadImage(state.queryUrl);
    const half = canvas.width / 2;
    const fit = (img) => Math.min(half / img.width, canvas.height / img.height);
    const sq = fit(query);
    ctx.drawImage(query, 0, 0, query.width * sq, query.height * sq);
    if (r.status !== "ok") return;
    const params = { traversal: r.traversal, image_id: r.image_id };
    const [mapImg, kp] = await Promise.all([
      loadImage(api.url("/v1/map/traversals/{traversal}/images/{image_id}", params)),
      api.get("/v1/map/traversals/{traversal}/images/{image_id}/keypoints", { params }),
    ]);
    const sm = fit(mapImg);
    ctx.drawImage(mapImg, half, 0, mapImg.width * sm, mapImg.height * sm);
    // keypoints are in each image's working frame: scale it to the drawn size
    const kx = (mapImg.width * sm) / kp.image_size[0];
    ctx.fillStyle = "rgba(255,255,255,0.55)";
    for (const [x, y] of kp.keypoints) ctx.fillRect(half + x * kx - 1, y * kx - 1, 2, 2);
    const m = r.inlier_matches;
    if (!m) return;
    const qx = (query.width * sq) / m.query_size[0], mx = (mapImg.width * sm) / m.map_size[0];
    ctx.strokeStyle = "rgba(46, 204, 113, 0.75)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let i = 0; i < m.query_xy.length; i++) {
      const q = m.query_xy[i], p = m.map_xy[i];
      ctx.moveTo(q[0] * qx, q[1] * qx);
      ctx.lineTo(half + p[0] * mx, p[1] * mx);
    }
    ctx.stroke();
    el("match-title").textContent = `${m.query_xy.length} inlier matches · ${kp.keypoints.length} map keypoints`;
    credloc.drawnMatches = m.query_xy.length;
  }

  document.addEventListener("DOMContentLoaded", () => init().catch((err) => credloc.message(el("error"), err.message)));
})();
