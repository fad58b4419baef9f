// The inspector page: reads the views and the rig, asks POST /v1/inspect (the picture) and
// POST /v1/solve (the goals' status), shows both, or the server's message.
"use strict";
const $ = (id) => document.getElementById(id);
const SCENES = ["env-1", "env-2", "env-3", "env-4", "env-5", "env-6", "env-7", "env-8", "env-9", "env-10"];

function headers() {
  const h = {"Content-Type": "application/json"};
  const key = $("key").value || sessionStorage.getItem("viik-key") || "";
  if (key) { h["Authorization"] = "Bearer " + key; sessionStorage.setItem("viik-key", key); }
  return h;
}

function base64(file) {
  return new Promise((resolve, reject) => {
    const reader = new FileReader();
    reader.onload = () => resolve(reader.result.split(",", 2)[1]);
    reader.onerror = () => reject(reader.error);
    reader.readAsDataURL(file);
  });
}

function numbers(text, n, name) {
  const values = text.trim().split(/[\s,]+/).filter((v) => v !== "").map(Number);
  if (values.length !== n || values.some((v) => !Number.isFinite(v))) {
    throw new Error(`${name}: give ${n} numbers`);
  }
  return values;
}

function showError(message) {
  $("error").textContent = message;
  $("error").hidden = false;
}

async function call(path, body) {
  const response = await fetch(path, {method: "POST", headers: headers(), body: JSON.stringify(body)});
  const data = await response.json().catch(() => null);
  if (!response.ok) {
    const detail = data && data.detail ? data.detail.map((d) => `${d.field}: ${d.message}`).join("\n") : response.statusText;
    throw new Error(`${response.status} ${data && data.error ? data.error : ""}\n${detail}`);
  }
  return data;
}

async function solve(event) {
  event.preventDefault();
  $("error").hidden = true;
  $("solve").disabled = true;
  try {
    const files = Array.from($("views").files);
    if (!files.length) throw new Error("views: choose one image per view");
    const images = {};
    for (const file of files) images[file.name.replace(/\.[^.]+$/, "")] = await base64(file);
    const body = {images, joint_state: numbers($("joints").value, 7, "joint state")};
    if ($("rig").files.length) body.rig = JSON.parse(await $("rig").files[0].text());
    if ($("scene").value) body.scene_id = $("scene").value;
    let pose = null;
    if ($("pose").value.trim()) {
      const p = numbers($("pose").value, 7, "target pose");
      pose = {position: p.slice(0, 3), orientation: {w: p[3], x: p[4], y: p[5], z: p[6]}};
      body.pose = pose;
    }
    const inspection = await call("/v1/inspect", body);
    $("picture").src = "data:image/png;base64," + inspection.picture_png;
    const rows = $("goals").querySelector("tbody");
    rows.replaceChildren();
    inspection.goals.forEach((g, i) => {
      const tr = document.createElement("tr");
      const exact = g.env_collision === null ? "–" : (g.env_collision ? "colliding" : "free");
      for (const [text, cls] of [[i + 1, ""], [g.predicted_free ? "free" : "colliding", g.predicted_free ? "free" : "colliding"],
                                 [(1000 * g.env_collision_score).toFixed(1), ""], [exact, exact], [g.valid ? "yes" : "no", ""]]) {
        const td = document.createElement("td");
        td.textContent = text;
        if (cls) td.className = cls;
        tr.appendChild(td);
      }
      rows.appendChild(tr);
    });
    let summary = `calibration agreement ${inspection.calibration_agreement === null ? "–" : inspection.calibration_agreement.toFixed(2)}` +
      `, unobserved ${(100 * inspection.unobserved_share).toFixed(1)} % of the grid`;
    let timings = {inspect: inspection.timings_ms};
    if (pose) {
      const solveBody = {image_key: inspection.image_key, poses: [pose], num_solutions: 200, refine: true,
                         collision_free_only: true, verify: Boolean(body.scene_id), fields: ["env_collision_score"]};
      if (body.rig) solveBody.rig = body.rig;
      if (body.scene_id) solveBody.scene_id = body.scene_id;
      const solved = await call("/v1/solve", solveBody);
      const r = solved.results[0];
      summary += `; solve: ${r.status}, ${r.found} of ${r.requested} goals` + (body.scene_id ? " verified free" : " predicted free");
      timings.solve = solved.timings_ms;
    }
    $("summary").textContent = summary;
    $("timings").textContent = JSON.stringify(timings, null, 1);
    $("results").hidden = false;
  } catch (error) {
    showError(error.message);
  } finally {
    $("solve").disabled = false;
  }
}

async function start() {
  for (const id of SCENES) {
    const option = document.createElement("option");
    option.value = option.textContent = id;
    $("scene").appendChild(option);
  }
  $("form").addEventListener("submit", solve);
  try {
    const response = await fetch("/v1/model", {headers: headers()});
    if (response.ok) $("model").textContent = "model: " + (await response.json()).model_id;
  } catch (error) { /* the page still works; the model name is only shown */ }
}
start();
