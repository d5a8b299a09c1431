// Error models: versions with their self-check calibration, reliability diagrams,
// sigma_c bounds by n_kpm bin; a side-by-side of two versions; the admin rebuild.
"use strict";
(function () {
  const { api, el, esc, fmt, pct } = credloc;
  const PALETTE = ["#1f6feb", "#d4a72c", "#3b4d7a", "#bf3989", "#0a7f6f", "#8250df", "#d1242f", "#5b8a72", "#8c959f"];
  credloc.plots = {};
  let summary = null;

  function meanEce(cal, kind) {
    if (!cal) return null;
    const v = Object.values(cal.per_traversal).map((t) => (t[kind] ? t[kind].ece : null)).filter((x) => x !== null);
    return v.length ? v.reduce((a, b) => a + b, 0) / v.length : null;
  }

  function showVersions() {
    const rows = summary.versions.map((v) => {
      const tags = [v.version === summary.served ? '<span class="badge ok">served</span>' : "", v.version === summary.current ? '<span class="badge">current</span>' : ""].join(" ");
      const warn = v.calibration ? v.calibration.warnings.length : null;
      return `<tr data-version="${esc(v.version)}"><td>${esc(v.version)} ${tags}</td><td>${esc(v.created_at)}</td>
        <td class="num">${v.n_records ?? "–"}</td><td class="num">${fmt(v.build_seconds, 0)}</td>
        <td class="num">${pct(meanEce(v.calibration, "gaussian"))}</td><td class="num">${pct(meanEce(v.calibration, "gmm"))}</td>
        <td class="num ${warn ? "warn" : ""}">${warn ?? "no self-check"}</td></tr>`;
    });
    el("versions").innerHTML = `<tr><th>version</th><th>created</th><th class="num">records</th><th class="num">build s</th>
      <th class="num">ECE Gaussian (mean)</th><th class="num">ECE GMM (mean)</th><th class="num">warnings</th></tr>` + rows.join("");
    const opts = summary.versions.map((v) => `<option value="${esc(v.version)}">${esc(v.version)}${v.version === summary.served ? " (served)" : ""}</option>`).join("");
    el("pick-a").innerHTML = opts;
    el("pick-b").innerHTML = '<option value="">(none)</option>' + opts;
    if (summary.served) el("pick-a").value = summary.served;
  }

  function reliabilityPlot(box, title, rel, kind, key) {
    const names = Object.keys(rel).filter((t) => rel[t][kind]);
    if (!names.length) { box.insertAdjacentHTML("beforeend", `<p class="muted">${title}: no self-check curves</p>`); return; }
    const xs = rel[names[0]][kind].levels.map(Number);
    const data = [xs, xs.slice(), ...names.map((t) => rel[t][kind].observed.map((v) => (v === null ? null : Number(v))))];
    const div = document.createElement("div");
    div.className = "plot";
    div.innerHTML = `<h3>${title}</h3>`;
    box.append(div);
    const series = [{ label: "nominal" }, { label: "ideal", stroke: "#8c959f", dash: [4, 4], width: 1 },
      ...names.map((t, i) => ({ label: `${t} (ECE ${pct(rel[t][kind].ece)})`, stroke: PALETTE[i % PALETTE.length], width: 2, points: { show: true, size: 4 } }))];
    credloc.plots[key] = { data, names, plot: credloc.plot(div, {
      height: 230, width: Math.max(260, box.clientWidth / 2 - 20), scales: { x: { time: false, range: [0, 1] }, y: { range: [0, 1] } }, series,
      axes: [{ label: "nominal level" }, { label: "held-out share inside" }],
    }, data) };
  }

  function boundsPlot(box, t, b, key) {
    const levels = ["0.68", "0.95", "0.997"].filter((c) => b.bins.length && c in b.bins[0].bounds_m);
    const xs = b.bins.map((bin) => Number(bin.n_kpm_range[0]));
    const data = [xs, ...levels.map((c) => b.bins.map((bin) => bin.bounds_m[c])), b.bins.map((bin) => bin.n_samples)];
    const div = document.createElement("div");
    div.className = "plot";
    div.innerHTML = `<h3>${esc(t)} (${esc(b.condition)}): sigma_c against n_kpm (bin lower edge), records per bin</h3>`;
    box.append(div);
    const series = [{ label: "n_kpm" }, ...levels.map((c, i) => ({ label: `sigma ${c} (m)`, stroke: PALETTE[i], width: 2, scale: "m", paths: uPlot.paths.stepped({ align: 1 }), points: { show: true } })),
      { label: "records", stroke: "#8c959f", scale: "n", width: 1, dash: [3, 3], paths: uPlot.paths.stepped({ align: 1 }) }];
    credloc.plots[key] = { data, plot: credloc.plot(div, {
      height: 190, width: Math.max(260, box.clientWidth - 20), scales: { x: { time: false }, m: {}, n: {} }, series,
      axes: [{ label: "n_kpm" }, { scale: "m", label: "m" }, { scale: "n", side: 1, label: "records", grid: { show: false } }],
    }, data) };
  }

  async function showVersion(column, version, slot) {
    column.innerHTML = `<h2>${esc(version)}</h2><div class="muted">loading…</div>`;
    const d = await api.get("/v1/error-models/{version}", { params: { version } });
    column.innerHTML = `<h2>${esc(version)} ${d.served ? '<span class="badge ok">served</span>' : ""}</h2>`;
    const cal = d.summary.calibration;
    if (cal) {
      const items = cal.warnings.map((w) => `<li class="${w.verdict === "overconfident" ? "bad" : "warn"}">${esc(w.message)}</li>`).join("");
      const list = `<ul class="warnings">${items || "<li class='ok'>no self-check warnings</li>"}</ul>`;
      const shown = cal.warnings.length > 4 ? `<details><summary>${cal.warnings.length} self-check warnings</summary>${list}</details>` : list;
      column.insertAdjacentHTML("beforeend", `<div class="muted">${esc(cal.method)}</div>${shown}`);
    } else column.insertAdjacentHTML("beforeend", '<p class="muted">no self-check (needs 3 database traversals)</p>');
    const plots = document.createElement("div");
    plots.className = "plots";
    column.append(plots);
    reliabilityPlot(plots, "reliability, Gaussian", d.reliability, "gaussian", `${slot}:reliability:gaussian`);
    reliabilityPlot(plots, "reliability, GMM", d.reliability, "gmm", `${slot}:reliability:gmm`);
    for (const [t, b] of Object.entries(d.bounds)) boundsPlot(column, t, b, `${slot}:bounds:${t}`);
  }

  async function showColumns() {
    const a = el("pick-a").value, b = el("pick-b").value;
    const cols = el("columns");
    cols.innerHTML = "";
    credloc.plots = {};
    cols.className = b ? "grid-half" : "";
    const ca = document.createElement("section"); ca.className = "panel"; cols.append(ca);
    const jobs = [showVersion(ca, a, "a")];
    if (b) { const cb = document.createElement("section"); cb.className = "panel"; cols.append(cb); jobs.push(showVersion(cb, b, "b")); }
    await Promise.all(jobs);
    credloc.modelsShown = a;
  }

  async function rebuild() {
    const msg = el("rebuild-msg");
    credloc.message(msg, "");
    let job;
    try {
      job = await api.post("/v1/admin/error-models/rebuild", { admin: true });
    } catch (err) {
      const why = err.status === 401 ? "type the admin token in the header first" : err.status === 403 ? "the token was refused" : "";
      credloc.message(msg, `Rebuild refused: ${err.message}${why ? ` (${why})` : ""}`);
      return;
    }
    credloc.message(msg, `rebuild ${job.job_id} ${job.state}`, "info");
    const bar = el("rebuild-progress");
    bar.hidden = false;
    for (;;) {
      await new Promise((r) => setTimeout(r, 1000));
      let j;
      try { j = await api.get("/v1/admin/jobs/{job_id}", { params: { job_id: job.job_id }, admin: true }); } catch (err) { credloc.message(msg, err.message); return; }
      const p = j.progress || {};
      const share = p.total ? p.done / p.total : 0;
      bar.firstElementChild.style.width = `${(100 * share).toFixed(1)}%`;
      el("rebuild-stage").textContent = p.stage ? `${p.stage}: ${p.done} / ${p.total}` : j.state;
      if (j.state === "succeeded" || j.state === "failed") {
        credloc.message(msg, j.state === "succeeded" ? `rebuilt: ${j.result && j.result.version}` : `rebuild failed: ${j.error}`, j.state === "succeeded" ? "info" : "error");
        if (j.state === "succeeded") await load();
        return;
      }
    }
  }

  async function load() {
    summary = await api.get("/v1/error-models");
    showVersions();
    if (summary.versions.length) await showColumns();
  }

  document.addEventListener("DOMContentLoaded", () => {
    credloc.header("models");
    el("pick-a").addEventListener("change", showColumns);
    el("pick-b").addEventListener("change", showColumns);
    el("rebuild").addEventListener("click", rebuild);
    el("versions").addEventListener("click", (e) => {
      const tr = e.target.closest("tr[data-version]");
      if (tr) { el("pick-a").value = tr.dataset.version; showColumns(); }
    });
    load().catch((err) => credloc.message(el("error"), err.message));
  });
})();
