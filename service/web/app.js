// The page of currents-service: it talks to the JSON API only (the same calls as curl).
"use strict";
const $ = (id) => document.getElementById(id);

async function api(path, options = {}) {
  const r = await fetch(path, options);
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail; } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${detail}`);
  }
  return r;
}

function metric() {
  const m = { metric: $("metric").value, kernel: $("kernel").value,
              lengthscale: parseFloat($("lengthscale").value), precision: $("precision").value };
  if (m.metric === "varifold") {
    m.orientation = $("orientation").value;
    if (m.orientation === "oriented") m.normal_lengthscale = parseFloat($("normal-lengthscale").value);
  }
  return m;
}

// the viewer (viewer.js, a module: it may load after this script)
function withViewer(f) {
  if (window.currentsViewer) return f(window.currentsViewer);
  return new Promise((ok) => document.addEventListener("viewer-ready", () => ok(f(window.currentsViewer)),
                                                       { once: true }));
}

const names = new Map(); // shape id -> the label the page shows
const kinds = new Map(); // shape id -> its kind (surface, curve, points)

// point sets take the metric measure and nothing else, other shapes anything but it: the
// metric follows the source chosen where it could not apply
function metricForSource() {
  const points = kinds.get($("source").value) === "points";
  const m = $("metric");
  if (points && m.value !== "measure") m.value = "measure";
  else if (!points && m.value === "measure") m.value = "currents";
  $("varifold-options").hidden = m.value !== "varifold";
}

// draw `layers` ([shape id or geometry, options, key label or null]) in the viewer with their
// key, framed unless `frame` is false (a slider's next position: the camera stays)
async function view(layers, frame = true) {
  return withViewer(async (v) => {
    const status = $("viewer-status");
    status.className = "";
    status.textContent = "";
    try {
      v.clear();
      const key = $("viewer-key");
      key.innerHTML = "";
      for (const [id, options, label] of layers) {
        await v.add(id, options);
        if (!label) continue;
        const li = document.createElement("li");
        li.style.setProperty("--c", options.colour || "#4c72b0");
        li.textContent = label;
        key.appendChild(li);
      }
      v.showArrows($("view-arrows").checked);
      if (frame) v.fit();
      else v.render();
    } catch (e) {
      status.textContent = e.message;
      status.className = "error";
    }
  });
}

function showShape(id) {
  return view([[id, {}, names.get(id) || id]]);
}

async function refresh() {
  const shapes = (await (await api("/shapes?limit=1000")).json()).shapes;
  const rows = $("shape-rows");
  rows.innerHTML = "";
  for (const s of shapes) {
    const tr = document.createElement("tr");
    const label = s.names.length ? s.names.join(" | ") : s.id;
    tr.innerHTML = `<td><input type="checkbox" class="pick" value="${s.id}"></td><td></td>
      <td>${s.kind}</td><td>${s.dim}</td><td>${s.n_vertices}</td><td>${s.n_elements}</td><td class="id">${s.id}</td>`;
    tr.children[1].textContent = label;
    rows.appendChild(tr);
  }
  for (const sel of [$("source"), $("target")]) {
    const keep = sel.value;
    sel.innerHTML = "";
    for (const s of shapes) {
      const o = document.createElement("option");
      o.value = s.id;
      o.textContent = (s.names[0] || s.id.slice(0, 12)) + ` (${s.kind})`;
      sel.appendChild(o);
    }
    if (keep) sel.value = keep;
  }
  if (shapes.length > 1 && $("target").selectedIndex === 0) $("target").selectedIndex = 1;
  const pick = $("view-shape");
  const shown = pick.value;
  pick.innerHTML = "";
  for (const s of shapes) {
    names.set(s.id, s.names[0] || s.id.slice(0, 12));
    kinds.set(s.id, s.kind);
    const o = document.createElement("option");
    o.value = s.id;
    o.textContent = names.get(s.id) + ` (${s.kind})`;
    pick.appendChild(o);
  }
  if (shown) pick.value = shown;
  metricForSource();
  if (shapes.length) await suggestLengthscales();
  if (!shown && shapes.length) await showShape(shapes[0].id); // the first shape, when the page opens
}

// lengthscales from the stored shapes' diameters, in the fields the user has not edited
async function suggestLengthscales() {
  const s = await (await api("/lengthscales")).json();
  const fill = [["lengthscale", s.lengthscale], ["reg-lengthscale", s.deformation_lengthscale],
                ["atlas-lengthscale", s.deformation_lengthscale]];
  for (const [id, value] of fill) {
    const field = $(id);
    if (!field.dataset.edited) {
      field.value = Number(value.toPrecision(3));
      field.title = `suggested: a ${id === "lengthscale" ? "tenth" : "fifth"} of the median diameter ` +
        `${s.median_diameter.toPrecision(4)} of ${s.shapes} shapes`;
    }
  }
}

async function upload(files) {
  for (const f of files) {
    const li = document.createElement("li");
    $("upload-log").appendChild(li);
    const body = new FormData();
    body.append("file", f, f.name);
    try {
      const rec = await (await api("/shapes", { method: "POST", body })).json();
      li.textContent = `${f.name}: ${rec.kind}, ${rec.n_vertices} vertices, ${rec.n_elements} elements`;
    } catch (e) {
      li.textContent = `${f.name}: ${e.message}`;
      li.className = "error";
    }
  }
  await refresh();
}

async function distance() {
  const body = JSON.stringify({ source: $("source").value, target: $("target").value,
                                metric: metric(), gradient: "source" });
  const headers = { "content-type": "application/json" };
  const out = $("distance-out");
  out.className = "";
  try {
    const d = await (await api("/distances", { method: "POST", body, headers })).json();
    out.textContent = `d² = ${d.squared_distance.toPrecision(8)} (± ${d.error_bound.toPrecision(2)}, ` +
      `${d.precision_used}), d = ${d.distance.toPrecision(8)}, ${d.elapsed_ms.toFixed(1)} ms`;
    const g = d.source_gradient;
    await view([
      [$("target").value, { colour: "#999999", opacity: 0.3 }, `${names.get($("target").value)} (target)`],
      [$("source").value, { values: g.map((row) => Math.hypot(...row)), arrows: g, label: "|d d² / d x|" },
       `${names.get($("source").value)} (source, by its gradient)`],
    ]);
    const png = await (await api("/distances/gradient.png", { method: "POST", body, headers })).blob();
    $("gradient-img").src = URL.createObjectURL(png);
    $("gradient-img").hidden = false;
  } catch (e) {
    out.textContent = e.message;
    out.className = "error";
  }
}

async function matrix() {
  const ids = [...document.querySelectorAll(".pick:checked")].map((c) => c.value);
  const status = $("matrix-status");
  status.className = "";
  try {
    const body = JSON.stringify({ shapes: ids.length ? ids : undefined, metric: metric() });
    const job = await (await api("/matrices", { method: "POST", body,
                                                headers: { "content-type": "application/json" } })).json();
    $("matrix-progress").hidden = false;
    refreshJobs();
    await follow(job.job_id, (j) => {
      $("matrix-progress").value = j.progress.fraction;
      status.textContent = `${j.status}: ${j.progress.done_pairs} / ${j.progress.total_pairs} pairs` +
        (j.eta_s != null ? `, ${j.eta_s.toFixed(1)} s left` : "");
    });
    await showMatrix(job.job_id);
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
  }
}

// a succeeded matrix job: its numbers as a table, the CSV, the heatmap and, for a square
// matrix, the embedding
async function showMatrix(jobId) {
  const csv = await (await api(`/jobs/${jobId}/result?format=csv`)).text();
  $("matrix-csv-link").href = URL.createObjectURL(new Blob([csv], { type: "text/csv" }));
  $("matrix-csv").hidden = false;
  matrixTable(csv);
  $("embedding-img").hidden = true;
  for (const [img, path] of [["heatmap-img", "heatmap.png"], ["embedding-img", "embedding.png"]]) {
    let png;
    try {
      png = await (await api(`/jobs/${jobId}/${path}`)).blob();
    } catch (e) {
      if (img === "embedding-img" && e.message.startsWith("409")) continue; // rows and columns apart: no embedding
      throw e;
    }
    $(img).src = URL.createObjectURL(png);
    $(img).hidden = false;
  }
}

// follow a job until it ends, `shown(status)` at least every 200 ms: each request waits up
// to 0.2 s and the service answers at once when the job ends; an error unless it succeeded
async function follow(jobId, shown) {
  for (;;) {
    const asked = performance.now();
    const j = await (await api(`/jobs/${jobId}?wait=0.2`)).json();
    shown(j);
    if (["succeeded", "failed", "cancelled"].includes(j.status)) {
      if (j.status !== "succeeded") throw new Error(j.error || j.status);
      return j;
    }
    const left = 200 - (performance.now() - asked); // a service that did not wait
    if (left > 0) await new Promise((ok) => setTimeout(ok, left));
  }
}

// a registration's or an atlas's status line
function iterations(j) {
  const r = j.registration;
  return `${j.status}: iteration ${j.progress.iteration} / ${j.progress.max_iterations}` +
    (r ? `, J = ${r.J.toPrecision(6)}` : "");
}

// the matrix's numbers as a table (its CSV: a header row, then a label and the row's numbers)
function matrixTable(csv) {
  const cells = (line) => line.split(/,(?=(?:[^"]*"[^"]*")*[^"]*$)/).map((c) => c.replace(/^"(.*)"$/, "$1").replace(/""/g, "\""));
  const rows = csv.trim().split("\n").map(cells);
  const table = document.createElement("table");
  rows.forEach((cells, i) => {
    const tr = table.insertRow();
    cells.forEach((c, j) => {
      const cell = document.createElement(i === 0 || j === 0 ? "th" : "td");
      cell.textContent = i > 0 && j > 0 && c !== "" ? Number(c).toPrecision(5) : c;
      tr.appendChild(cell);
    });
  });
  $("matrix-table").replaceChildren(table);
}

// J and the data term by iteration, on a log scale
function drawCurve(points) {
  const c = $("reg-curve"), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  if (!points.length) return;
  const series = [["J", "#4c72b0"], ["data_term", "#dd8452"]];
  const values = points.flatMap((p) => series.map(([k]) => p[k])).filter((v) => v > 0);
  const lo = Math.log10(Math.min(...values)), hi = Math.log10(Math.max(...values)) + 1e-9;
  const last = Math.max(points[points.length - 1].iteration, 1);
  const x = (i) => 40 + (c.width - 50) * (i / last), y = (v) => c.height - 20 - (c.height - 30) *
    ((Math.log10(Math.max(v, 10 ** lo)) - lo) / (hi - lo || 1));
  ctx.font = "11px sans-serif";
  series.forEach(([k, colour], s) => {
    ctx.strokeStyle = ctx.fillStyle = colour;
    ctx.beginPath();
    points.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, x(p.iteration), y(p[k])));
    ctx.stroke();
    ctx.fillText(`${k} ${points[points.length - 1][k].toPrecision(4)}`, 50 + 130 * s, 12);
  });
  ctx.fillStyle = "#666";
  ctx.fillText(`iteration ${last}`, c.width - 90, c.height - 5);
  ctx.fillText(`1e${hi.toFixed(1)}`, 2, 20);
  ctx.fillText(`1e${lo.toFixed(1)}`, 2, c.height - 20);
}

let registering = null; // the running registration's job id

async function register() {
  const status = $("reg-status");
  status.className = "";
  const source = $("source").value, target = $("target").value;
  const points = [];
  try {
    const body = JSON.stringify({
      source, target, metric: metric(),
      deformation: { lengthscale: parseFloat($("reg-lengthscale").value) },
      noise_std: parseFloat($("reg-noise").value), max_iterations: parseInt($("reg-iterations").value, 10),
    });
    const job = await (await api("/registrations", { method: "POST", body,
                                                     headers: { "content-type": "application/json" } })).json();
    registering = job.job_id;
    $("reg-cancel").disabled = false;
    refreshJobs();
    await follow(job.job_id, (j) => {
      const r = j.registration;
      if (r && (!points.length || points[points.length - 1].iteration !== r.iteration)) {
        points.push(r);
        drawCurve(points);
      }
      status.textContent = iterations(j);
    });
    const result = await (await api(`/jobs/${job.job_id}/result`)).json();
    drawCurve(result.history); // every iteration, the polls' gaps filled
    status.textContent = `succeeded: J ${result.history[0].J.toPrecision(5)} -> ${result.J.toPrecision(5)} ` +
      `in ${result.iterations} iterations`;
    await showRegistration(result, [source], [target]);
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
  } finally {
    registering = null;
    $("reg-cancel").disabled = true;
  }
}

// one answer a list an object (a job of several objects) or the one object's
function objectsOf(value, several) {
  return several ? value : [value];
}

// a registration's answer in the viewer: each source (faint), its target and its deformed
// source; `sources`, `targets` the objects' shape ids
async function showRegistration(result, sources, targets) {
  const several = Array.isArray(result.deformed_vertices[0][0]);
  const deformed = objectsOf(result.deformed_vertices, several);
  const named = (ids, what) => (ids.length > 1 ? `${ids.length} objects (${what})` : `${names.get(ids[0])} (${what})`);
  const layers = [];
  sources.forEach((source, k) => {
    layers.push([source, { colour: "#999999", opacity: 0.35 }, k ? null : named(sources, "source")]);
    layers.push([targets[k], { colour: "#dd8452" }, k ? null : named(targets, "target")]);
    layers.push([source, { colour: "#4c72b0", vertices: deformed[k] },
                 k ? null : named(sources, "source").replace("(source)", "deformed")]);
  });
  await view(layers);
}

// a template object's geometry for the viewer: (m, d) vertices and its faces or edges (a
// point set's elements are its points, one index each)
function geometryOf(vertices, elements) {
  if (!elements.length || elements[0].length === 1) return { vertices };
  return elements[0].length === 3 ? { vertices, faces: elements } : { vertices, edges: elements };
}

let atlasShown = null; // the atlas drawn in the viewer: {result, several}

// a succeeded atlas in the viewer, its modes in the mode list, at 0 standard deviations
async function showAtlas(jobId) {
  const result = await (await api(`/jobs/${jobId}/result`)).json();
  atlasShown = { result, several: Array.isArray(result.template_vertices[0][0]) };
  const pick = $("atlas-mode");
  pick.innerHTML = "";
  for (const m of result.statistics.modes) {
    const o = document.createElement("option");
    o.value = m.mode;
    o.textContent = `${m.mode + 1} (${(100 * m.explained_variance).toFixed(1)}% of the variance)`;
    pick.appendChild(o);
  }
  $("atlas-sd").value = 0;
  $("atlas-sd").disabled = !result.statistics.modes.length;
  $("atlas-view").hidden = false;
  await drawAtlas(true);
}

// the atlas at the mode and standard deviations chosen: the template shot along the mode,
// over the template (faint) and the template deformed onto each subject
async function drawAtlas(frame = false) {
  if (!atlasShown) return;
  const { result, several } = atlasShown;
  const sd = parseInt($("atlas-sd").value, 10);
  const signed = `${sd > 0 ? "+" : ""}${sd} sd`;
  $("atlas-sd-value").textContent = signed;
  const template = objectsOf(result.template_vertices, several);
  const elements = objectsOf(result.template_elements, several);
  const mode = result.statistics.modes[parseInt($("atlas-mode").value, 10)];
  const shot = sd === 0 || !mode ? template : mode.meshes.find((m) => m.sd === sd).vertices;
  const layers = [];
  if ($("atlas-subjects").checked) {
    result.subjects.forEach((s, i) => objectsOf(s.deformed_vertices, several).forEach((v, k) => layers.push(
      [geometryOf(v, elements[k]), { colour: "#dd8452", opacity: 0.3 },
       i || k ? null : `the template deformed onto each of ${result.subjects.length} subjects`])));
  }
  if (sd !== 0) {
    template.forEach((v, k) => layers.push([geometryOf(v, elements[k]), { colour: "#999999", opacity: 0.45 },
                                            k ? null : "template"]));
  }
  const label = sd === 0 ? "template" : `template, mode ${mode.mode + 1} at ${signed}`;
  shot.forEach((v, k) => layers.push([geometryOf(v, elements[k]), { colour: "#4c72b0" }, k ? null : label]));
  await view(layers, frame);
}

async function cancelRegistration() {
  if (registering) await api(`/jobs/${registering}?cancel_only=true`, { method: "DELETE" });
}

async function atlas() {
  const ids = [...document.querySelectorAll(".pick:checked")].map((c) => c.value);
  const status = $("atlas-status");
  status.className = "";
  try {
    if (ids.length < 2) throw new Error("tick at least two shapes");
    const body = JSON.stringify({
      subjects: ids, template: "medoid", metric: metric(),
      deformation: { lengthscale: parseFloat($("atlas-lengthscale").value) },
      noise_std: parseFloat($("atlas-noise").value),
      max_iterations: parseInt($("atlas-iterations").value, 10),
      orient_template: $("atlas-orient").checked,
    });
    const job = await (await api("/atlases", { method: "POST", body,
                                               headers: { "content-type": "application/json" } })).json();
    $("atlas-progress").hidden = false;
    refreshJobs();
    await follow(job.job_id, (j) => {
      $("atlas-progress").value = j.progress.fraction;
      status.textContent = iterations(j);
    });
    const modes = await (await api(`/jobs/${job.job_id}/modes`)).json();
    const ev = modes.explained_variance.slice(0, 3).map((v) => (100 * v).toFixed(1) + "%").join(", ");
    status.textContent += `; modes explain ${ev}`;
    const png = await (await api(`/jobs/${job.job_id}/atlas.png`)).blob();
    $("atlas-img").src = URL.createObjectURL(png);
    $("atlas-img").hidden = false;
    await showAtlas(job.job_id);
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
  }
}

// the caller's jobs, newest first, each with what can be done to it; polled while any runs
async function jobs() {
  const status = $("jobs-status");
  let list;
  try {
    list = (await (await api("/jobs?limit=100")).json()).jobs;
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
    return;
  }
  const rows = $("job-rows");
  rows.innerHTML = "";
  for (const j of list) {
    const tr = rows.insertRow();
    tr.dataset.job = j.job_id;
    tr.dataset.status = j.status;
    const p = j.progress;
    const progress = "iteration" in p ? `${p.iteration} / ${p.max_iterations} iterations`
      : `${p.done_pairs} / ${p.total_pairs} pairs`;
    const cells = [j.kind, j.status + (j.error ? `: ${j.error}` : ""), progress,
                   j.created_at.replace("T", " ").slice(0, 19), j.job_id];
    for (const text of cells) tr.insertCell().textContent = text;
    tr.cells[4].className = "id";
    const actions = tr.insertCell();
    const button = (label, f) => {
      const b = document.createElement("button");
      b.textContent = label;
      b.dataset.action = label;
      b.addEventListener("click", async () => {
        status.textContent = "";
        status.className = "";
        try {
          await f();
        } catch (e) {
          status.textContent = e.message;
          status.className = "error";
        }
        await refreshJobs();
      });
      actions.appendChild(b);
    };
    const running = ["queued", "running"].includes(j.status);
    // cancel_only: a job that ended since the list was drawn is left, not deleted
    if (running) button("cancel", () => api(`/jobs/${j.job_id}?cancel_only=true`, { method: "DELETE" }));
    if (["failed", "cancelled"].includes(j.status)) {
      button("resume", () => api(`/jobs/${j.job_id}/resume`, { method: "POST" }));
    }
    if (j.status === "succeeded") {
      const show = {
        matrix: () => showMatrix(j.job_id),
        registration: async () => {
          const r = await (await api(`/jobs/${j.job_id}/result`)).json();
          await showRegistration(r, [r.source].flat(), [r.target].flat());
        },
        atlas: () => showAtlas(j.job_id),
      }[j.kind];
      if (show) button("show", show);
    }
    if (!running) button("delete", () => api(`/jobs/${j.job_id}`, { method: "DELETE" }));
  }
  clearTimeout(jobsTimer);
  if (list.some((j) => ["queued", "running"].includes(j.status))) jobsTimer = setTimeout(refreshJobs, 1000);
}

let jobsTimer = null;
let jobsDone = Promise.resolve();

// one listing at a time, in the order asked
function refreshJobs() {
  jobsDone = jobsDone.then(jobs, jobs);
  return jobsDone;
}

$("files").addEventListener("change", (e) => upload(e.target.files));
const drop = $("drop");
drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => { e.preventDefault(); drop.classList.remove("over"); upload(e.dataTransfer.files); });
$("all").addEventListener("change", (e) => document.querySelectorAll(".pick").forEach((c) => { c.checked = e.target.checked; }));
$("distance-go").addEventListener("click", distance);
$("matrix-go").addEventListener("click", matrix);
$("atlas-go").addEventListener("click", atlas);
$("reg-go").addEventListener("click", register);
$("reg-cancel").addEventListener("click", cancelRegistration);
$("view-shape").addEventListener("change", (e) => showShape(e.target.value));
for (const id of ["lengthscale", "reg-lengthscale", "atlas-lengthscale"]) {
  $(id).addEventListener("input", () => { $(id).dataset.edited = "1"; });
}
$("view-arrows").addEventListener("change", (e) => withViewer((v) => v.showArrows(e.target.checked)));
$("metric").addEventListener("change", () => { $("varifold-options").hidden = $("metric").value !== "varifold"; });
$("jobs-refresh").addEventListener("click", refreshJobs);
$("source").addEventListener("change", metricForSource);
$("atlas-sd").addEventListener("input", () => drawAtlas());
$("atlas-mode").addEventListener("change", () => drawAtlas());
$("atlas-subjects").addEventListener("change", () => drawAtlas());
refresh();
refreshJobs();
