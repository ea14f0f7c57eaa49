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
  return { metric: $("metric").value, kernel: $("kernel").value,
           lengthscale: parseFloat($("lengthscale").value), precision: $("precision").value };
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
    for (;;) {
      const j = await (await api(`/jobs/${job.job_id}`)).json();
      $("matrix-progress").value = j.progress.fraction;
      status.textContent = `${j.status}: ${j.progress.done_pairs} / ${j.progress.total_pairs} pairs` +
        (j.eta_s != null ? `, ${j.eta_s.toFixed(1)} s left` : "");
      if (["succeeded", "failed", "cancelled"].includes(j.status)) {
        if (j.status !== "succeeded") throw new Error(j.error || j.status);
        break;
      }
      await new Promise((ok) => setTimeout(ok, 200));
    }
    for (const [img, path] of [["heatmap-img", "heatmap.png"], ["embedding-img", "embedding.png"]]) {
      const png = await (await api(`/jobs/${job.job_id}/${path}`)).blob();
      $(img).src = URL.createObjectURL(png);
      $(img).hidden = false;
    }
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
  }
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
    for (;;) {
      const j = await (await api(`/jobs/${job.job_id}`)).json();
      $("atlas-progress").value = j.progress.fraction;
      const r = j.registration;
      status.textContent = `${j.status}: iteration ${j.progress.iteration} / ${j.progress.max_iterations}` +
        (r ? `, J = ${r.J.toPrecision(6)}` : "");
      if (["succeeded", "failed", "cancelled"].includes(j.status)) {
        if (j.status !== "succeeded") throw new Error(j.error || j.status);
        break;
      }
      await new Promise((ok) => setTimeout(ok, 200));
    }
    const modes = await (await api(`/jobs/${job.job_id}/modes`)).json();
    const ev = modes.explained_variance.slice(0, 3).map((v) => (100 * v).toFixed(1) + "%").join(", ");
    status.textContent += `; modes explain ${ev}`;
    const png = await (await api(`/jobs/${job.job_id}/atlas.png`)).blob();
    $("atlas-img").src = URL.createObjectURL(png);
    $("atlas-img").hidden = false;
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
  }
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
refresh();
