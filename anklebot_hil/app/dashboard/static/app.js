// anklebot-hil dashboard page: one WebSocket, three uPlot time plots, panels, operator controls.
// No build step: plain ES2017, uPlot vendored under static/vendor/.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const SEV = ["ok", "warn", "limit", "stop"];
  const PALETTE = ["#e06c00", "#1f9d55", "#7b3fbf", "#1f6feb", "#c2185b", "#00897b", "#795548", "#5c6bc0"];
  const st = {
    ws: null, windowS: 10, columns: [], estimators: [], cols: {}, cycle: [],
    alive: false, controls: false, readOnly: null, flagShown: {}, updates: 0, messages: 0, lastPanel: null, lastReply: null, dirty: false, backoff: 500,
  };
  window.dash = st; // for tests and for curious operators (read-only use)

  function fmt(v, d = 3) { return v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(d); }

  // ---------------------------------------------------------------- plots
  let plots = {};
  function mkPlot(el, series, height) {
    const opts = {
      width: el.clientWidth || 800, height: height,
      scales: { x: { time: false }, y: { range: (u, lo, hi) => (hi - lo < 1e-9 ? [lo - 1, hi + 1] : uPlot.rangeNum(lo, hi, 0.1, true)) } },
      axes: [{ label: "t (s)", stroke: "#6b7585", grid: { stroke: "#eef0f3" } }, { stroke: "#6b7585", grid: { stroke: "#eef0f3" }, size: 52 }],
      legend: { live: false },
      cursor: { show: false },
      series: [{ label: "t" }].concat(series),
    };
    return new uPlot(opts, [[]].concat(series.map(() => [])), el);
  }
  function buildPlots() {
    for (const p of Object.values(plots)) p.u.destroy();
    const obsColor = {};
    st.estimators.forEach((e) => { if (!(e.observer in obsColor)) obsColor[e.observer] = PALETTE[Object.keys(obsColor).length % PALETTE.length]; });
    const showAct = $("show-act").checked;
    const tq = [{ col: "tau_lc_nm", s: { label: "load cell", stroke: "#111", width: 2.2 } }];
    for (const e of st.estimators) {
      if (e.model === "int" || showAct) {
        tq.push({ col: e.column, s: { label: e.label, stroke: obsColor[e.observer], width: 1.4, dash: e.model === "int" ? undefined : [6, 4] } });
      }
    }
    if (showAct) tq.push({ col: "true_tau_a_nm", s: { label: "true τa (emulator)", stroke: "#888", width: 1.6, dash: [2, 3] } });
    const defs = {
      theta: { el: "plot-theta", h: 230, s: [{ col: "theta_rad", s: { label: "θ", stroke: "#1f6feb", width: 2 } },
                                            { col: "theta_ref_rad", s: { label: "θref", stroke: "#999", width: 1.5, dash: [6, 4] } }] },
      torque: { el: "plot-torque", h: 260, s: tq },
      cmd: { el: "plot-cmd", h: 160, s: [{ col: "tau_cmd_nm", s: { label: "τcmd", stroke: "#c2185b", width: 1.6 } }] },
    };
    plots = {}; st.plots = plots;
    for (const [k, d] of Object.entries(defs)) {
      const el = $(d.el); el.innerHTML = "";
      plots[k] = { u: mkPlot(el, d.s.map((x) => x.s), d.h), cols: d.s.map((x) => x.col) };
    }
    st.dirty = true;
  }
  $("show-act").addEventListener("change", buildPlots);
  window.addEventListener("resize", () => { for (const p of Object.values(plots)) p.u.setSize({ width: p.u.root.parentNode.clientWidth, height: p.u.height }); });

  // Draws at most once per data frame (the dirty flag) and never while the tab is hidden: a user
  // with many tabs open pays for the one on screen only (data is still kept, the panels catch up
  // when the tab is shown again).
  function redraw() {
    if (st.dirty && st.cols.t_s && !document.hidden) {
      st.dirty = false;
      const t = st.cols.t_s;
      for (const p of Object.values(plots)) p.u.setData([t].concat(p.cols.map((c) => st.cols[c] || [])));
      st.updates += 1;
    }
    requestAnimationFrame(redraw);
  }
  requestAnimationFrame(redraw);
  document.addEventListener("visibilitychange", () => {
    if (document.hidden) return;
    st.dirty = true;
    if (st.pendingPanel) { const m = st.pendingPanel; st.pendingPanel = null; onPanel(m); }
  });

  // ---------------------------------------------------------------- data
  function onData(m) {
    if (m.reset) { st.cycle = []; st.cols = {}; }
    st.cycle = st.cycle.concat(m.cycle);
    for (const c of st.columns) st.cols[c] = (st.cols[c] || []).concat(m[c] || m.cycle.map(() => null));
    const t = st.cols.t_s;
    if (t && t.length) {
      const tmin = t[t.length - 1] - st.windowS;
      let k = 0; while (k < t.length && t[k] < tmin) k++;
      if (k) { st.cycle = st.cycle.slice(k); for (const c of Object.keys(st.cols)) st.cols[c] = st.cols[c].slice(k); }
      $("tnow").textContent = fmt(t[t.length - 1], 2) + " s";
    }
    st.dirty = true;
  }
  // the latest row, by cycle (tests compare it with a Zenoh subscriber)
  st.latest = function () {
    const n = st.cycle.length; if (!n) return null;
    const row = { cycle: st.cycle[n - 1] }; for (const c of st.columns) row[c] = st.cols[c][n - 1]; return row;
  };

  function table(el, rows) {
    el.innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  }
  function onPanel(m) {
    st.lastPanel = m;
    if (document.hidden) { st.alive = !!m.alive; st.pendingPanel = m; return; } // no DOM work for a tab nobody sees
    setAlive(m.alive);
    const v = m.view || {}; // formatted by the dashboard (window.py Window.view): what is shown
    $("mode").textContent = v.mode || "—";
    $("experiment").textContent = v.experiment || "—";
    $("segment").textContent = v.segment || "—";
    $("motor").textContent = m.motor_enabled === true ? "enabled" : m.motor_enabled === false ? "disabled" : "—";
    table($("nrmse"), st.estimators.map((e) => [`${e.label} <small>vs ${e.reference === "tau_lc_nm" ? "load cell" : "true τa"}</small>`,
      (v.nrmse || {})[e.column] || "—"]));
    table($("timing"), v.timing || []);
    const fr = [];
    for (const [k, v] of Object.entries(m.frames || {})) {
      if (v !== null && typeof v === "object") { const sum = Object.values(v).reduce((a, b) => a + (typeof b === "number" ? b : 0), 0); fr.push(["CAN " + k.replace(/_/g, " "), sum]); }
      else fr.push(["CAN " + k.replace(/_/g, " "), v]);
    }
    const s = (m.stream || {}).state || {};
    fr.push(["stream batches", s.messages ?? "—"], ["lost batches / cycles", `${s.lost_batches ?? "—"} / ${s.lost_cycles ?? "—"}`], ["publisher dropped", s.publisher_dropped ?? "—"]);
    table($("frames"), fr);
    const sev = $("severity"); sev.dataset.sev = m.severity; sev.textContent = SEV[m.severity] || `sev${m.severity}`;
    const body = $("flags").tBodies[0];
    if (body.rows.length !== m.flags.length) {
      body.innerHTML = m.flags.map((f) => `<tr id="flag-${f.name}"><td>${f.name}</td><td class="sevname s${f.severity}">${SEV[f.severity]}</td><td><span class="st"></span></td><td class="ev"></td></tr>`).join("");
    }
    const latched = [];
    m.flags.forEach((f, i) => {
      const tr = body.rows[i];
      if (tr.dataset.state !== f.state) {
        tr.dataset.state = f.state; tr.cells[2].firstChild.textContent = f.state;
        const t = st.cols.t_s; st.flagShown[f.name] = { state: f.state, page_t: t && t.length ? t[t.length - 1] : null };
      }
      tr.cells[3].textContent = f.last_event_t === null ? "" : fmt(f.last_event_t, 3);
      if (f.state === "latched") latched.push(f.name);
    });
    $("latched-names").textContent = latched.join(", ");
    $("banner-latched").hidden = latched.length === 0;
  }
  function setAlive(alive) {
    st.alive = !!alive;
    const p = $("pill-daemon"); p.dataset.state = alive ? "alive" : "offline"; p.textContent = alive ? "daemon: alive" : "daemon: offline";
    $("banner-offline").hidden = st.alive && st.ws && st.ws.readyState === 1;
    const off = !(st.alive && st.ws && st.ws.readyState === 1);
    for (const el of document.querySelectorAll(".controls button, .controls select")) el.disabled = off;
  }

  // ---------------------------------------------------------------- commands
  let nextId = 1;
  function send(verb, args) {
    if (!st.ws || st.ws.readyState !== 1) return;
    const id = nextId++;
    st.ws.send(JSON.stringify({ type: "cmd", id: id, verb: verb, args: args || {} }));
    const r = $("reply"); if (!r) return; r.dataset.ok = ""; r.textContent = `${verb}: sent, waiting for the daemon…`;
  }
  function onReply(m) {
    st.lastReply = m;
    const r = $("reply"); if (!r) return; r.dataset.ok = m.ok ? "true" : "false";
    const detail = m.ok ? (m.result !== undefined ? JSON.stringify(m.result) : "") : (m.error || JSON.stringify(m));
    r.textContent = `${m.verb}: ${m.ok ? "ok" : "error"}${detail ? " — " + detail : ""}`;
  }
  function confirmThen(text, fn) {
    const d = $("confirm"); $("confirm-text").textContent = text;
    $("confirm-ok").onclick = () => { d.close(); fn(); };
    $("confirm-cancel").onclick = () => d.close();
    d.showModal();
  }
  // a read-only dashboard's page has no controls at all; an operator dashboard's page shows them
  // once its socket says it may command (the per-start token, kept in the cookie)
  if ($("controls")) {
    $("btn-start").onclick = () => send("start_experiment", { experiment: +$("sel-exp").value, user: +$("sel-user").value });
    $("btn-stop").onclick = () => send("stop_experiment");
    $("btn-mode").onclick = () => send("set_mode", { mode: $("sel-mode").value });
    $("btn-disable").onclick = () => send("disable_motor");
    $("btn-enable").onclick = () => confirmThen("Enable the motor? The robot will apply torque to the patient's ankle.", () => send("enable_motor"));
    $("btn-reset").onclick = () => confirmThen("Reset latched faults? Only after the cause is cleared and the patient is safe.", () => send("reset_faults"));
  }
  function onAccess(m) {
    st.controls = !!m.controls; st.readOnly = m.read_only;
    if ($("controls")) $("controls").hidden = !st.controls;
    $("readonly").hidden = st.controls;
    $("readonly-reason").textContent = m.read_only || "";
    const p = $("pill-role"); p.dataset.state = st.controls ? "operator" : "read-only";
    p.textContent = st.controls ? "view: operator" : "view: read-only";
  }

  // ---------------------------------------------------------------- socket
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}/ws`);
    st.ws = ws;
    const pill = $("pill-ws"); pill.dataset.state = "connecting"; pill.textContent = "page: connecting";
    ws.onopen = () => { pill.dataset.state = "open"; pill.textContent = "page: live"; st.backoff = 500; setAlive(st.alive); };
    ws.onmessage = (ev) => {
      let m; try { m = JSON.parse(ev.data); } catch (e) { return; }
      st.messages += 1;
      if (m.type === "data") onData(m);
      else if (m.type === "panel") onPanel(m);
      else if (m.type === "hello") {
        st.windowS = m.window_s; $("device").textContent = m.device_id || ""; st.columns = m.columns; st.estimators = m.estimators; buildPlots();
      } else if (m.type === "access") onAccess(m);
      else if (m.type === "reply") onReply(m);
      else if (m.type === "error") { st.lastError = m.error; }
    };
    ws.onclose = () => {
      pill.dataset.state = "closed"; pill.textContent = "page: reconnecting";
      setAlive(false);
      setTimeout(connect, st.backoff); st.backoff = Math.min(5000, st.backoff * 2);
    };
  }
  setAlive(false);
  connect();
})();
