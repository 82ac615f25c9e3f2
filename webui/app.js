// HRT1 operator console: one page, hash routes, the REST API of server/app.py.
"use strict";
const $ = (sel, el = document) => el.querySelector(sel);
const esc = (s) => String(s ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
const state = { token: "", timers: [], sources: [] };

// ---------------------------------------------------------------- token + API
(function initToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    localStorage.setItem("hrt1_token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + "#/");
  }
  state.token = localStorage.getItem("hrt1_token") || "";
  const input = $("#token");
  input.value = state.token;
  input.addEventListener("change", () => { state.token = input.value.trim(); localStorage.setItem("hrt1_token", state.token); });
})();

function showError(msg) {
  const el = $("#error");
  if (!msg) { el.hidden = true; el.textContent = ""; return; }
  el.hidden = false; el.textContent = msg;
}

async function api(method, path, body, opts = {}) {
  const headers = {};
  if (state.token) headers["Authorization"] = "Bearer " + state.token;
  let payload;
  if (body instanceof FormData) payload = body;
  else if (body !== undefined) { headers["Content-Type"] = "application/json"; payload = JSON.stringify(body); }
  let r;
  try {
    r = await fetch(path, { method, headers, body: payload });
  } catch (e) {
    const msg = `the console does not answer (${e.message})`;
    if (!opts.quiet) showError(msg);
    throw new Error(msg);
  }
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { detail: text }; }
  if (!r.ok) {
    const msg = `${method} ${path}: ${r.status} ${data && data.detail ? data.detail : r.statusText}`;
    if (!opts.quiet) showError(msg);
    const err = new Error(msg); err.status = r.status; throw err;
  }
  return data;
}
const withToken = (url) => state.token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(state.token) : url;

// ---------------------------------------------------------------- header: E-STOP, robot pill
$("#estop").addEventListener("click", async () => {
  try { await api("POST", "/api/robot/estop"); showError(""); flash("E-STOP sent"); }
  catch (e) { /* shown */ }
});
function flash(text) { const p = $("#robot-pill"); p.textContent = text; }

async function pollRobot() {
  try {
    const s = await api("GET", "/api/robot", undefined, { quiet: true });
    const p = $("#robot-pill");
    p.textContent = s.connected ? `robot: ${s.estop ? "E-STOP" : s.mode}` : "robot offline";
    p.className = "pill " + (!s.connected || !s.answering ? "bad" : s.estop ? "warn" : "ok");
    p.title = s.text;
  } catch { const p = $("#robot-pill"); p.textContent = "console offline"; p.className = "pill bad"; }
}
setInterval(pollRobot, 1000); pollRobot();

// ---------------------------------------------------------------- router
function clearPage() {
  state.timers.forEach(clearInterval); state.timers = [];
  state.sources.forEach((s) => s.close()); state.sources = [];
}
async function route() {
  clearPage(); showError("");
  const h = location.hash.replace(/^#\/?/, "");
  const [page, arg] = [h.split("/")[0], decodeURIComponent(h.split("/").slice(1).join("/"))];
  document.querySelectorAll("nav a[data-nav]").forEach((a) => a.classList.toggle("active", a.dataset.nav === (page || "demos")));
  const view = $("#view");
  try {
    if (!page) await pageDemos(view);
    else if (page === "demo") await pageDemo(view, arg);
    else if (page === "jobs") await pageJobs(view, arg);
    else if (page === "executions") await pageExecutions(view);
    else if (page === "execution") await pageExecution(view, arg);
    else if (page === "robot") await pageRobot(view);
    else view.textContent = "no such page";
  } catch (e) { showError(e.message); }
}
window.addEventListener("hashchange", route);

// ---------------------------------------------------------------- demos
async function pageDemos(view) {
  const demos = await api("GET", "/api/demos");
  view.innerHTML = `<h2>Demos</h2>
    <p><input type="file" id="upload" accept=".zip,.bag,.mcap,.db3"> <button id="do-upload">Import (zip of a demo folder, or a ROS bag)</button></p>
    <div class="cards" id="cards"></div>
    <h3>Trash</h3><div id="trash"></div>`;
  $("#cards").innerHTML = demos.map((d) => `
    <div class="card" data-demo="${esc(d.name)}">
      <a href="#/demo/${encodeURIComponent(d.name)}"><img alt="${esc(d.name)}" src="${withToken(d.thumbnail || "")}"></a>
      <h3><a href="#/demo/${encodeURIComponent(d.name)}">${esc(d.name)}</a></h3>
      <div>${d.ok ? `${d.frames} frames · ${esc(d.task || "")} · ${esc(d.role || "")}` : `<span class="status-failed">${esc(d.error)}</span>`}</div>
      <div>${badges(d.derived || {})}</div>
      <button class="del" data-name="${esc(d.name)}">Delete</button>
    </div>`).join("") || "<p>No demos yet.</p>";
  view.querySelectorAll("button.del").forEach((b) => b.addEventListener("click", () => deleteDemo(b.dataset.name)));
  $("#do-upload").addEventListener("click", async () => {
    const f = $("#upload").files[0];
    if (!f) { showError("choose a file first"); return; }
    const fd = new FormData(); fd.append("file", f);
    await api("POST", "/api/demos/import", fd); route();
  });
  const trash = await api("GET", "/api/trash");
  $("#trash").innerHTML = trash.map((t) => `<div>${esc(t.name)} (deleted ${esc(t.deleted)}) <button data-tid="${esc(t.trash_id)}">Restore</button></div>`).join("") || "<p>Empty.</p>";
  $("#trash").querySelectorAll("button").forEach((b) => b.addEventListener("click", async () => {
    await api("POST", `/api/trash/${encodeURIComponent(b.dataset.tid)}/restore`); route();
  }));
}
function badges(d) {
  const b = (t, on) => `<span class="badge ${on ? "yes" : ""}">${t}</span>`;
  return b("masks" + (d.masks && d.masks.length ? ": " + d.masks.join(", ") : ""), d.masks && d.masks.length) +
    b("hands", d.hands) + b("transfer", d.transfer && d.transfer.key);
}
async function deleteDemo(name) {
  if (!confirm(`Delete demo ${name}? It goes to the trash (restorable until purged).`)) return;
  const typed = prompt(`Type the demo's name (${name}) to confirm:`);
  if (typed !== name) { showError("not deleted: the name did not match"); return; }
  await api("DELETE", `/api/demos/${encodeURIComponent(name)}?confirm=${encodeURIComponent(typed)}`);
  route();
}

// ---------------------------------------------------------------- one demo
async function pageDemo(view, name) {
  const d = await api("GET", `/api/demos/${encodeURIComponent(name)}`);
  const demos = await api("GET", "/api/demos");
  const lives = demos.filter((x) => x.name !== name && x.ok);
  const prefer = lives.find((x) => x.name === name + "-live") || lives.find((x) => x.role === "live") || lives[0];
  view.innerHTML = `<h2>Demo ${esc(name)}</h2>
    <p>${d.frames} frames · task ${esc(d.task)} · objects ${esc(JSON.stringify(d.objects))} · ${badges(d.derived)}</p>
    <p>Frame <input id="scrub" type="range" min="0" max="${d.frames - 1}" value="${d.meta.grasp_frame ?? 0}" style="width:400px">
       <span id="frame-no"></span></p>
    <div class="frames">
      <figure><img id="img-colour" alt="colour"><figcaption>colour</figcaption></figure>
      <figure><img id="img-depth" alt="depth"><figcaption>depth</figcaption></figure>
      <figure><img id="img-overlay" alt="overlay"><figcaption>masks, hand keypoints, gripper</figcaption></figure>
    </div>
    <div class="panel"><h3>Processing</h3>
      <button class="primary" id="run-understand">Run understand</button>
      <button class="primary" id="run-transfer">Run transfer</button>
      <span style="margin-left:20px">New execution with live frames
        <select id="live">${lives.map((x) => `<option ${prefer && x.name === prefer.name ? "selected" : ""}>${esc(x.name)}</option>`).join("")}</select>
        <button class="primary" id="new-exec">Open execution</button></span>
    </div>
    <div class="panel"><h3>Jobs of this demo</h3><div id="demo-jobs"></div></div>`;
  const show = () => {
    const i = $("#scrub").value;
    $("#frame-no").textContent = `${i} (${d.frame_ids[i]})`;
    for (const k of ["colour", "depth", "overlay"]) $("#img-" + k).src = withToken(`/api/demos/${encodeURIComponent(name)}/frames/${i}/${k}.jpg?v=${Date.now() % 100000}`);
  };
  $("#scrub").addEventListener("input", show); show();
  const submit = async (kind) => { const j = await api("POST", "/api/jobs", { kind, inputs: { demo: name } }); follow(j.id); refreshJobs(); };
  $("#run-understand").addEventListener("click", () => submit("understand"));
  $("#run-transfer").addEventListener("click", () => submit("transfer"));
  $("#new-exec").addEventListener("click", async () => {
    const ex = await api("POST", "/api/executions", { demo: name, live: $("#live").value });
    location.hash = `#/execution/${encodeURIComponent(ex.id)}`;
  });
  const refreshJobs = async () => {
    const jobs = await api("GET", `/api/jobs?demo=${encodeURIComponent(name)}&limit=20`, undefined, { quiet: true });
    if (!$("#demo-jobs")) return;
    $("#demo-jobs").innerHTML = jobTable(jobs);
    bindJobButtons($("#demo-jobs"));
  };
  refreshJobs();
  state.timers.push(setInterval(refreshJobs, 1000));
}

function follow(jobId) {
  const src = new EventSource(withToken(`/api/jobs/${encodeURIComponent(jobId)}/events`));
  state.sources.push(src);
  src.onmessage = (m) => {
    const ev = JSON.parse(m.data);
    if (ev.type === "job" && ev.status === "failed") showError(`job ${jobId} failed: ${ev.error}`);
    if (ev.type === "job" && ["succeeded", "failed", "cancelled", "interrupted"].includes(ev.status)) src.close();
  };
}

function jobTable(jobs) {
  return `<table class="jobs"><tr><th>job</th><th>kind</th><th>demo</th><th>status</th><th>progress</th><th>message / error</th><th></th></tr>` +
    jobs.map((j) => `<tr data-job="${esc(j.id)}" data-status="${esc(j.status)}">
      <td><a href="#/jobs/${encodeURIComponent(j.id)}">${esc(j.id)}</a></td><td>${esc(j.kind)}</td><td>${esc(j.demo || "")}</td>
      <td class="status-${esc(j.status)}">${esc(j.status)}${j.reused_from ? " (reused)" : ""}</td>
      <td><progress max="1" value="${j.progress}"></progress></td>
      <td>${j.error ? `<span class="status-failed job-error">${esc(j.error)}</span>` : esc(j.message)}</td>
      <td>${["queued", "running"].includes(j.status) ? `<button data-cancel="${esc(j.id)}">Cancel</button>` : `<button data-rerun="${esc(j.id)}">Rerun</button>`}</td></tr>`).join("") + "</table>";
}
function bindJobButtons(el) {
  el.querySelectorAll("button[data-cancel]").forEach((b) => b.addEventListener("click", () => api("POST", `/api/jobs/${b.dataset.cancel}/cancel`)));
  el.querySelectorAll("button[data-rerun]").forEach((b) => b.addEventListener("click", () => api("POST", `/api/jobs/${b.dataset.rerun}/rerun`)));
}

// ---------------------------------------------------------------- jobs
async function pageJobs(view, jobId) {
  view.innerHTML = `<h2>Jobs</h2><div id="jobs"></div><div id="job-detail"></div>`;
  const refresh = async () => {
    const jobs = await api("GET", "/api/jobs?limit=50", undefined, { quiet: true });
    if (!$("#jobs")) return;
    $("#jobs").innerHTML = jobTable(jobs); bindJobButtons($("#jobs"));
  };
  await refresh();
  state.timers.push(setInterval(refresh, 1500));
  if (jobId) {
    const j = await api("GET", `/api/jobs/${encodeURIComponent(jobId)}`);
    $("#job-detail").innerHTML = `<div class="panel"><h3>${esc(j.id)} (${esc(j.kind)})</h3>
      <p>status <b id="jd-status">${esc(j.status)}</b> <progress id="jd-progress" max="1" value="${j.progress}"></progress> <span id="jd-msg">${esc(j.message)}</span></p>
      <p class="status-failed" id="jd-error">${esc(j.error || "")}</p>
      <p>inputs <code>${esc(JSON.stringify(j.inputs))}</code> params <code>${esc(JSON.stringify(j.params))}</code></p>
      <div class="log" id="jd-log">${esc((j.log_tail || []).join("\n"))}</div>
      <p>result <code>${esc(JSON.stringify(j.result))}</code></p></div>`;
    const src = new EventSource(withToken(`/api/jobs/${encodeURIComponent(jobId)}/events`));
    state.sources.push(src);
    src.onmessage = (m) => {
      const ev = JSON.parse(m.data);
      if (ev.type === "job_log") { const l = $("#jd-log"); l.textContent += "\n" + ev.line; l.scrollTop = l.scrollHeight; }
      if (ev.type === "job" && $("#jd-status")) {
        $("#jd-status").textContent = ev.status; $("#jd-progress").value = ev.progress || 0;
        $("#jd-msg").textContent = ev.message || ""; $("#jd-error").textContent = ev.error || "";
      }
    };
  }
}

// ---------------------------------------------------------------- executions
async function pageExecutions(view) {
  const xs = await api("GET", "/api/executions");
  view.innerHTML = `<h2>Executions</h2><table><tr><th>execution</th><th>demo</th><th>live</th><th>status</th></tr>` +
    xs.map((x) => `<tr><td><a href="#/execution/${encodeURIComponent(x.id)}">${esc(x.id)}</a></td><td>${esc(x.demo)}</td><td>${esc(x.live)}</td><td>${esc(x.status)}</td></tr>`).join("") + "</table>";
}

async function pageExecution(view, exId) {
  const health = await api("GET", "/api/health");
  await api("POST", `/api/executions/${encodeURIComponent(exId)}/view`);
  const viser = health.viser_port ? `http://${location.hostname}:${health.viser_port}/` : "";
  view.innerHTML = `<h2>Execution ${esc(exId)}</h2>
    <div class="exec">
      <div>${viser ? `<iframe id="view3d" src="${viser}" title="3D pose check"></iframe>` : "<p>3D view disabled (--no-viser).</p>"}</div>
      <div>
        <div class="panel"><h3>Status: <span id="ex-status"></span></h3><div id="ex-error" class="status-failed"></div></div>
        <div class="panel"><h3>Object poses</h3><div id="ex-objects"></div></div>
        <div class="panel steps"><h3>Steps</h3>
          <button id="btn-base" class="primary">Optimize base</button>
          <button id="btn-move">Move base</button>
          <button id="btn-traj" class="primary">Optimize trajectory</button>
          <label title="look again from the new base pose and plan from the re-aligned poses (unchecked: the first look moved by odometry, open loop)"><input type="checkbox" id="closed-loop" checked> closed loop</label>
          <button id="btn-exec" class="primary">Execute</button>
          <div id="ex-plan"></div>
        </div>
        <div class="panel" id="ex-relook-panel" hidden><h3>Second look (after the base move)</h3><div id="ex-relook"></div></div>
        <div class="panel"><h3>Result</h3><div id="ex-result">not executed yet</div></div>
        <div class="panel"><h3>Record</h3><div class="log" id="ex-steps"></div></div>
      </div>
    </div>`;
  const post = (what, body) => async (ev) => {
    ev.target.disabled = true;
    try { await api("POST", `/api/executions/${encodeURIComponent(exId)}/${what}`, body && body()); } catch (e) { /* shown */ }
    refresh();
  };
  $("#btn-base").addEventListener("click", post("optimize-base"));
  $("#btn-move").addEventListener("click", post("move-base"));
  $("#btn-traj").addEventListener("click", post("optimize-trajectory", () => ({ closed_loop: $("#closed-loop").checked })));
  $("#btn-exec").addEventListener("click", post("execute"));
  let lastError = "";
  const refresh = async () => {
    let x;
    try { x = await api("GET", `/api/executions/${encodeURIComponent(exId)}`, undefined, { quiet: true }); }
    catch (e) { showError(e.message); return; }
    if (!$("#ex-status")) return;  // the page changed while the request was out
    $("#ex-status").textContent = x.status;
    $("#ex-error").textContent = x.error || "";
    if (x.error && x.error !== lastError) { lastError = x.error; showError(`execution ${exId}: ${x.error}`); }
    $("#ex-objects").innerHTML = objectRows(x.objects, "first", !x.run);
    const rl = x.relook;
    $("#ex-relook-panel").hidden = !rl;
    if (rl) {
      const d = rl.drift, ev = rl.error_vs_truth;
      const mm = (v) => (1000 * v).toFixed(1) + " mm", rad = (v) => v.toFixed(4) + " rad";
      $("#ex-relook").innerHTML = `<div>status <b id="relook-status">${esc(rl.status)}</b>${rl.error ? ` <span class="status-failed">${esc(rl.error)}</span>` : ""}</div>
        <div>frames: <a href="#/demo/${encodeURIComponent(rl.live)}">${esc(rl.live)}</a> (${rl.frames})${rl.head ? ` · head pan ${rl.head.pan.toFixed(3)}, tilt ${rl.head.tilt.toFixed(3)} rad` : ""}</div>
        ${d ? `<div id="relook-drift">drift corrected (odometry vs second look): ${mm(d.translation_m)}, ${rad(d.rotation_rad)} (dx ${mm(d.dx_m)}, dy ${mm(d.dy_m)}, yaw ${rad(d.yaw_rad)})</div>` : ""}
        ${ev ? `<div>vs the simulation's true base motion: odometry ${mm(ev.odometry.translation_m)} / ${rad(ev.odometry.rotation_rad)}, second look ${mm(ev.second_look.translation_m)} / ${rad(ev.second_look.rotation_rad)}</div>` : ""}
        <div>${objectRows(rl.objects || {}, "second", !x.run && ["awaiting_approval", "approved"].includes(rl.status))}</div>`;
    }
    view.querySelectorAll("button[data-approve]").forEach((b) => b.addEventListener("click", () => approve(b.dataset.approve, b.dataset.look, true)));
    view.querySelectorAll("button[data-reject]").forEach((b) => b.addEventListener("click", () => approve(b.dataset.reject, b.dataset.look, false)));
    const approved = Object.values(x.objects).every((o) => o.approved === true);
    const busy = (s) => s && ["queued", "running", "moving"].includes(s.status);
    $("#btn-base").disabled = !approved || busy(x.base) || !!x.run;
    $("#btn-move").disabled = !(x.base && x.base.status === "succeeded") || busy(x.base_motion) || !!x.run;
    $("#btn-traj").disabled = !(x.base_motion && x.base_motion.status === "succeeded") || busy(x.trajectory) || !!x.run;
    $("#btn-exec").disabled = !(x.trajectory && x.trajectory.status === "succeeded" && x.trajectory.passed) || !!x.run;
    const rlOk = !(x.trajectory && x.trajectory.closed_loop) || (rl && Object.values(rl.objects || {}).every((o) => o.approved === true));
    $("#btn-exec").disabled = $("#btn-exec").disabled || !rlOk;
    $("#btn-traj").disabled = $("#btn-traj").disabled || (rl && ["pointing_head", "capturing", "segmenting", "aligning"].includes(rl.status));
    const b = x.base && x.base.base;
    $("#ex-plan").innerHTML = (b ? `<div>base: x ${b.x.toFixed(3)} m, y ${b.y.toFixed(3)} m, θ ${b.theta.toFixed(3)} rad</div>` : "") +
      (x.base_motion ? `<div>base motion: ${esc(x.base_motion.status)}${x.base_motion.position_error_m != null ? `, ${(1000 * x.base_motion.position_error_m).toFixed(1)} mm off` : ""}</div>` : "") +
      (x.trajectory ? `<div id="traj-info">trajectory (${x.trajectory.closed_loop ? "closed loop: from the second look" : "open loop: first look moved by odometry"}): ${esc(x.trajectory.status)}${x.trajectory.duration_s ? `, ${x.trajectory.duration_s.toFixed(1)} s, checks ${x.trajectory.passed ? "passed" : "FAILED"}` : ""}</div>` : "");
    const r = x.run;
    if (r) {
      const t = r.tracking;
      $("#ex-result").innerHTML = `<div>run ${esc(r.plan_id)}: <b>${esc(r.status)}</b> ${esc(r.reason || "")}</div>` +
        (t ? `<div id="tracking" class="metric">E_trans ${(1000 * t.e_trans).toFixed(2)} mm · E_rot ${t.e_rot.toFixed(4)} rad</div><div>${t.n} samples</div>` : "");
    }
    $("#ex-steps").textContent = (x.steps || []).map((s) => `${new Date(s.ts * 1000).toLocaleTimeString()} ${s.step}: ${s.status} ${Object.keys(s.detail).length ? JSON.stringify(s.detail) : ""}`).join("\n");
  };
  const approve = async (obj, look, ok) => {
    try {
      await api("POST", `/api/executions/${encodeURIComponent(exId)}/objects/${encodeURIComponent(obj)}/approve?look=${look}`, { approved: ok });
    } catch (e) { /* shown */ }
    refresh();
  };
  await refresh();
  state.timers.push(setInterval(refresh, 700));
}

// one line per object pose (flagged first): score against the alignment's own flag threshold, approval buttons
function objectRows(objects, look, enabled) {
  const objs = Object.entries(objects).sort((a, b) => (b[1].flagged ? 1 : 0) - (a[1].flagged ? 1 : 0));
  return objs.map(([n, o]) => `<div class="obj" data-object="${esc(n)}" data-look="${look}">
    ${o.flagged ? '<span class="badge flag">FLAGGED</span>' : ""}<b>${esc(n)}</b> (${esc(o.role)}):
    ${o.status === "succeeded" ? `score ${Number(o.score).toFixed(2)}${o.flag_below != null ? ` (flagged below ${Number(o.flag_below).toFixed(2)})` : ""} · ${esc(o.source)}` : `<span class="${o.error ? "status-failed" : ""}">${esc(o.error || o.status)}</span>`}
    · <span class="approval">${o.approved === true ? (o.approved_by === "auto" ? "approved (auto: not flagged)" : "approved") : o.approved === false ? "rejected" : "not checked"}</span><br>
    <button data-approve="${esc(n)}" data-look="${look}" ${o.status !== "succeeded" || !enabled ? "disabled" : ""}>Approve</button>
    <button data-reject="${esc(n)}" data-look="${look}" ${o.status !== "succeeded" || !enabled ? "disabled" : ""}>Reject</button></div>`).join("");
}

// ---------------------------------------------------------------- robot
async function pageRobot(view) {
  view.innerHTML = `<h2>Robot</h2><div class="panel"><div id="rb-text"></div>
    <p><button id="rb-clear">Clear e-stop</button></p><table id="rb-joints"></table><p id="rb-base"></p></div>
    <div class="panel"><h3>Head camera</h3><img id="rb-cam" alt="camera" style="width:480px"></div>`;
  $("#rb-clear").addEventListener("click", () => api("POST", "/api/robot/clear-estop"));
  $("#rb-cam").src = withToken("/api/stream.mjpg?fps=5");
  const refresh = async () => {
    const s = await api("GET", "/api/robot", undefined, { quiet: true });
    if (!$("#rb-text")) return;
    $("#rb-text").innerHTML = `<b class="${s.connected && s.answering ? "status-succeeded" : "status-failed"}">${esc(s.text)}</b>` + (s.estop ? ' <span class="badge flag">E-STOP LATCHED</span>' : "");
    $("#rb-joints").innerHTML = Object.entries(s.joints || {}).map(([n, v]) => `<tr><td>${esc(n)}</td><td>${v.toFixed(4)}</td></tr>`).join("");
    $("#rb-base").textContent = s.base ? `base (odom): x ${s.base.x.toFixed(3)} m, y ${s.base.y.toFixed(3)} m, θ ${s.base.theta.toFixed(3)} rad` : "no odometry";
  };
  await refresh();
  state.timers.push(setInterval(refresh, 500));
}

route();
