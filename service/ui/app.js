// The operator page: vanilla JS, no build step. Every change goes through the REST API with the
// signed-in key (Authorization: Bearer), so it is authorised and audited exactly like REST.
"use strict";

(() => {
  const OBJ = ["throughput", "cycle_time", "energy", "precision", "wear", "safety"];
  const LABEL = {
    throughput: "Throughput", cycle_time: "Cycle time", energy: "Energy",
    precision: "Precision", wear: "Wear", safety: "Safety",
  };
  const KEY_STORE = "apo-morl.api-key";
  const RANK = { viewer: 0, operator: 1, admin: 2 };
  const NEUTRAL = {
    demand_ratio: 1.0, energy_price: "normal", quality_audit: false,
    maintenance_due: false, people_present: false, hour: null,
  };
  // Context presets toggle one field each, so they combine (people present during peak demand).
  const PRESETS = [
    { id: "peak_demand", label: "Peak demand", on: (c) => c.demand_ratio > 1.1,
      set: (c, on) => ({ ...c, demand_ratio: on ? 1.3 : 1.0 }) },
    { id: "off_peak", label: "Off-peak", on: (c) => c.energy_price === "off_peak",
      set: (c, on) => ({ ...c, energy_price: on ? "off_peak" : "normal" }) },
    { id: "quality_audit", label: "Quality audit", on: (c) => c.quality_audit,
      set: (c, on) => ({ ...c, quality_audit: on }) },
    { id: "maintenance", label: "Maintenance", on: (c) => c.maintenance_due,
      set: (c, on) => ({ ...c, maintenance_due: on }) },
    { id: "people_present", label: "People present", on: (c) => c.people_present,
      set: (c, on) => ({ ...c, people_present: on }) },
  ];
  const KPIS = [
    ["throughput_ppm", "Throughput", "parts/min", 1],
    ["cycle_time_s", "Cycle time", "s", 2],
    ["energy_per_placement_j", "Energy / part", "J", 0],
    ["placement_error_mm", "Placement error", "mm", 2],
    ["wear_per_placement", "Wear / part", "", 2],
    ["min_separation_m", "Min separation", "m", 2],
    ["placed_ok", "Placed OK", "", 0],
    ["success_rate", "Success rate", "%", 1, 100],
    ["collisions", "Collisions", "", 0],
  ];
  const STATUS = [["tick", "Tick"], ["sim_time", "Sim time"], ["episode", "Episode"], ["phase", "Phase"],
    ["entry", "Active entry"], ["pinned", "Pinned"]];
  const LOOP = [["ticks", "Ticks", 0], ["missed", "Missed deadlines", 0], ["late", "Late ticks", 0],
    ["compute_p99_ms", "Compute p99", 2, "ms"], ["lateness_p99_ms", "Lateness p99", 2, "ms"],
    ["switch_p99_ms", "Switch p99", 1, "ms"], ["stream_hz", "Stream", 1, "Hz"],
    ["render_fps", "Cell view", 1, "fps"], ["render_ms", "Render", 1, "ms/frame"]];
  const WINDOW = 600; // ticks on the timing chart (30 s at 20 Hz)
  const IFACE_COLOR = { rest: "#7c3aed", opcua: "#0d9488", ui: "#16a34a", system: "#64748b" };

  const $ = (sel) => document.querySelector(sel);
  const el = (tag, attrs = {}, text) => {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  };
  // Writes only what changed: the page repaints less, which matters when the browser shares the edge box.
  const setText = (sel, text) => {
    const e = typeof sel === "string" ? $(sel) : sel;
    if (e.textContent !== text) e.textContent = text;
  };
  const setClass = (e, cls) => { if (e.className !== cls) e.className = cls; };
  const svgEl = (tag, attrs = {}) => {
    const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    return e;
  };

  const state = {
    key: null, role: null, ws: null, retry: null,
    policies: null, archiveVersion: null, last: null,
    requested: null, local: null, editUntil: 0,
    samples: [], switches: [], prefilled: false,
    msgTimes: [], frameUrl: null, frames: 0, switchCount: null, auditTimer: null, paretoLook: "", paintTimer: null, paintedAt: 0,
  };

  // --- REST ------------------------------------------------------------------------------
  class ApiError extends Error {
    constructor(status, detail) {
      super(status ? `Refused (${status}): ${detail}` : detail);
      this.status = status;
    }
  }

  function detailText(detail) {
    if (Array.isArray(detail)) return detail.map((d) => `${(d.loc || []).slice(-1)[0] || ""}: ${d.msg}`).join("; ");
    return typeof detail === "string" ? detail : JSON.stringify(detail);
  }

  async function api(method, path, body) {
    const headers = { Authorization: `Bearer ${state.key}`, "x-apo-client": "ui" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let res;
    try {
      res = await fetch(path, { method, headers, cache: "no-store",
        body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (e) {
      throw new ApiError(0, `the service is unreachable (${e.message})`);
    }
    if (!res.ok) {
      let detail = res.statusText;
      try { detail = detailText((await res.json()).detail); } catch (_) { /* not JSON */ }
      throw new ApiError(res.status, detail);
    }
    return res.json();
  }

  // A refused change is shown where the operator looks; a 401 means the key is gone: sign out.
  async function act(what, fn) {
    try {
      const out = await fn();
      scheduleAudit(300);
      return out;
    } catch (e) {
      showError(`${what}: ${e.message}`);
      if (e.status === 401) signOut(e.message);
      return null;
    }
  }

  function showError(text) {
    const box = $("#errors");
    const div = el("div", { class: "toast", role: "alert" }, text);
    const close = el("button", { type: "button", "aria-label": "dismiss" }, "×");
    close.addEventListener("click", () => div.remove());
    div.append(close);
    box.prepend(div);
    while (box.children.length > 4) box.lastChild.remove();
    setTimeout(() => div.remove(), 12000);
  }

  // --- sign-in ---------------------------------------------------------------------------
  async function signIn(key) {
    state.key = key;
    let who;
    try {
      who = await api("GET", "/api/v1/whoami");
    } catch (e) {
      state.key = null;
      sessionStorage.removeItem(KEY_STORE);
      $("#login-error").textContent = e.status === 401 ? `Sign-in refused: ${e.message}` : e.message;
      showLogin();
      return;
    }
    sessionStorage.setItem(KEY_STORE, key);
    state.role = who.role;
    document.body.dataset.role = who.role;
    $("#role").textContent = `${who.role}`;
    $("#login").hidden = true;
    $("#app").hidden = false;
    $("#logout").hidden = false;
    applyRole();
    await loadPolicies();
    refreshAudit();
    connect();
  }

  function signOut(reason) {
    sessionStorage.removeItem(KEY_STORE);
    state.key = null;
    state.role = null;
    if (state.ws) state.ws.close(1000, "signed out");
    state.ws = null;
    clearTimeout(state.retry);
    document.body.dataset.role = "";
    $("#login-error").textContent = reason || "";
    showLogin();
  }

  function showLogin() {
    $("#app").hidden = true;
    $("#logout").hidden = true;
    $("#login").hidden = false;
    $("#api-key").focus();
  }

  const canOperate = () => RANK[state.role] >= RANK.operator;

  function applyRole() {
    const ro = !canOperate();
    for (const input of document.querySelectorAll("#sliders input, #presets button")) input.disabled = ro;
    $("#readonly-note").hidden = !ro;
    $("#prio-caption").textContent = ro ? "read-only" : "drag: the others rescale so the sum stays 1";
  }

  // --- the stream --------------------------------------------------------------------------
  function connect() {
    clearTimeout(state.retry);
    const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/stream`);
    ws.binaryType = "blob";
    state.ws = ws;
    ws.onopen = () => ws.send(JSON.stringify({ key: state.key, view: !document.hidden }));
    ws.onmessage = (ev) => {
      if (typeof ev.data !== "string") { onFrame(ev.data); return; }
      const msg = JSON.parse(ev.data);
      if (msg.type === "tick") onTick(msg);
      else if (msg.type === "hello") setConn(true, "live");
      else if (msg.type === "error") showError(`Stream refused (${msg.status}): ${msg.detail}`);
    };
    ws.onclose = (ev) => {
      if (state.ws !== ws) return;
      setConn(false, "offline");
      if (ev.code === 4401) { signOut(`Stream refused: ${ev.reason}`); return; }
      if (state.key) { setConn(false, "reconnecting…"); state.retry = setTimeout(connect, 1000); }
    };
  }

  function setConn(on, text) {
    const c = $("#conn");
    setText(c, text);
    setClass(c, `pill ${on ? "on" : "off"}`);
  }

  document.addEventListener("visibilitychange", () => {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) {
      state.ws.send(JSON.stringify({ type: "view", on: !document.hidden }));
    }
  });

  function onFrame(blob) {
    const url = URL.createObjectURL(blob);
    const img = $("#cell");
    const old = state.frameUrl;
    state.frameUrl = url;
    img.src = url;
    if (old) URL.revokeObjectURL(old);
    state.frames += 1;
    img.dataset.frames = String(state.frames);
  }

  function onTick(m) {
    const now = performance.now();
    state.msgTimes.push(now);
    if (state.msgTimes.length > 21) state.msgTimes.shift();
    state.last = m;
    $("#kpis").dataset.updates = String(Number($("#kpis").dataset.updates) + 1);
    if (state.archiveVersion !== null && m.archive.version !== state.archiveVersion) loadPolicies();
    if (!state.prefilled) prefill(m.tick);
    for (const s of m.samples) state.samples.push(s);
    if (state.samples.length > WINDOW) state.samples.splice(0, state.samples.length - WINDOW);
    for (const s of m.switches) state.switches.push(s);
    if (state.switches.length > 100) state.switches.splice(0, state.switches.length - 100);
    if (state.switchCount !== null && m.loop.switches !== state.switchCount) scheduleAudit(500);
    state.switchCount = m.loop.switches;
    // Paint at most 5 times a second: every message carries all the ticks since the last one.
    if (!state.paintTimer) state.paintTimer = setTimeout(paint, Math.max(0, 200 - (now - state.paintedAt)));
  }

  function paint() {
    state.paintTimer = null;
    state.paintedAt = performance.now();
    const m = state.last;
    if (!m || !state.key) return;
    if (state.paintedAt > state.editUntil) { state.requested = m.requested; renderSliders(m.requested); }
    renderStatus(m);
    renderPresets(m.context);
    setText("#prio-source", m.source);
    const look = `${m.entry}|${m.pinned}|${m.requested.map((v) => v.toFixed(3))}`;
    if (look !== state.paretoLook) { state.paretoLook = look; highlightPareto(m); }
    drawTiming();
    renderSwitches();
  }

  // The chart starts full: the last 30 s of raw tick timings, once.
  async function prefill(tick) {
    state.prefilled = true;
    try {
      const r = await api("GET", `/api/v1/loop/samples?since_tick=${Math.max(0, tick - WINDOW)}`);
      const old = r.compute_s.map((c, i) => [r.first_tick + i, c * 1e3, r.lateness_s[i] * 1e3]);
      const first = state.samples.length ? state.samples[0][0] : Infinity;
      state.samples = old.filter((s) => s[0] < first).concat(state.samples).slice(-WINDOW);
      const firstSwitch = state.switches.length ? state.switches[0][0] : Infinity;
      state.switches = r.switches.map((s) => [s.tick, s.interface, s.latency_s * 1e3])
        .filter((s) => s[0] < firstSwitch).concat(state.switches).slice(-100);
    } catch (e) {
      showError(`Loop history: ${e.message}`);
    }
  }

  // --- KPIs and status ---------------------------------------------------------------------
  function buildPanels() {
    const kpis = $("#kpis");
    for (const [key, label, unit] of KPIS) {
      const d = el("div");
      d.append(el("dt", {}, label));
      const dd = el("dd", { id: `kpi-${key}` }, "–");
      d.append(dd, el("small", {}, unit));
      kpis.append(d);
    }
    for (const [key, label] of STATUS) {
      const d = el("div", { class: "status" });
      d.append(el("dt", {}, label), el("dd", { id: `st-${key}` }, "–"));
      kpis.append(d);
    }
    for (const id of ["protective", "reduced", "fallback", "person", "belt", "tcp"]) {
      $("#safety").append(el("span", { class: "pill", id: `flag-${id}` }, ""));
    }
    const loop = $("#loop");
    for (const [key, label, , unit] of LOOP) {
      const d = el("div");
      d.append(el("dt", {}, label), el("dd", { id: `loop-${key}` }, "–"), el("small", {}, unit || ""));
      loop.append(d);
    }
  }

  const fmt = (v, digits, scale = 1) => (v === null || v === undefined || Number.isNaN(v)
    ? "–" : (v * scale).toFixed(digits));

  function streamHz() {
    const t = state.msgTimes;
    return t.length >= 2 ? ((t.length - 1) * 1000) / (t[t.length - 1] - t[0]) : 0;
  }

  function renderStatus(m) {
    for (const [key, , , digits, scale] of KPIS) setText(`#kpi-${key}`, fmt(m.kpis[key], digits, scale));
    setText("#st-tick", String(m.tick));
    setText("#st-sim_time", `${m.sim_time.toFixed(1)} s`);
    setText("#st-episode", String(m.episode));
    setText("#st-phase", m.phase);
    setText("#st-entry", `${m.entry} (${m.mode})`);
    setText("#st-pinned", m.pinned || "no");
    setText("#kpi-caption", `episode ${m.episode} · ${m.totals.placed_ok} placed in total`);
    const loop = { ...m.loop, stream_hz: streamHz(), render_fps: m.render.fps, render_ms: m.render.render_ms_p50 };
    for (const [key, , digits] of LOOP) setText(`#loop-${key}`, fmt(loop[key], digits));
    const rs = $("#run-state");
    setText(rs, m.state);
    setClass(rs, `pill state-${m.state}`);
    setConn(true, `live ${streamHz().toFixed(0)} Hz`);
    const r = m.render;
    setText("#cell-caption", r.error ? r.error
      : `${r.width}×${r.height} · ${r.fps.toFixed(1)} fps · ${r.render_ms_p50.toFixed(0)} ms/frame`);
    const sf = m.safety;
    flag("protective", sf.protective_stop, "protective stop", "bad");
    flag("reduced", sf.reduced_speed, "reduced speed", "warn");
    flag("fallback", sf.fallback_active, "scripted fallback", "bad");
    setText("#flag-person", `person ${sf.person_separation_m.toFixed(2)} m`);
    setText("#flag-belt", `belt ${m.belt_speed.toFixed(2)} m/s`);
    setText("#flag-tcp", `tcp ${m.tcp_speed.toFixed(2)} m/s`);
    $("#unpin").hidden = !m.pinned || !canOperate();
  }

  function flag(id, on, text, kind) {
    const e = $(`#flag-${id}`);
    setText(e, on ? text : `no ${text}`);
    setClass(e, `pill ${on ? kind : "ok"}`);
  }

  // --- priorities ----------------------------------------------------------------------------
  function buildSliders() {
    const box = $("#sliders");
    for (const o of OBJ) {
      const row = el("div", { class: "slider" });
      const input = el("input", { type: "range", id: `w-${o}`, min: "0", max: "1", step: "0.01", "data-obj": o });
      input.addEventListener("input", onSliderInput);
      input.addEventListener("change", onSliderChange);
      row.append(el("label", { for: `w-${o}` }, LABEL[o]), input, el("output", { id: `wv-${o}`, for: `w-${o}` }, "–"),
        el("span", { class: "entry-w", id: `we-${o}`, title: "weight of the active entry" }, ""));
      box.append(row);
    }
  }

  // Set one weight and rescale the others so the six still sum to 1 (equal shares if they were all 0).
  function rebalance(w, i, v) {
    v = Math.min(1, Math.max(0, v));
    const others = w.reduce((s, x, j) => (j === i ? s : s + x), 0);
    return w.map((x, j) => (j === i ? v : others > 1e-9 ? (x * (1 - v)) / others : (1 - v) / (w.length - 1)));
  }

  function onSliderInput(ev) {
    const i = OBJ.indexOf(ev.target.dataset.obj);
    state.local = rebalance(state.local || (state.requested || OBJ.map(() => 1 / 6)).slice(), i, Number(ev.target.value));
    state.editUntil = performance.now() + 2000;
    renderSliders(state.local, ev.target);
  }

  async function onSliderChange() {
    const w = state.local;
    state.local = null;
    if (!w) return;
    state.editUntil = performance.now() + 1000;
    const r = await act("Priorities", () => api("PUT", "/api/v1/priorities", { weights: w }));
    if (r) {
      state.requested = r.requested;
      renderSliders(r.requested);
    } else if (state.last) {
      state.editUntil = 0;
      renderSliders(state.last.requested);
    }
  }

  function renderSliders(w, skip) {
    if (!w) return;
    OBJ.forEach((o, i) => {
      const input = $(`#w-${o}`);
      if (input !== skip && Math.abs(Number(input.value) - w[i]) > 0.006) input.value = String(w[i]);
      setText(`#wv-${o}`, w[i].toFixed(2));
      const ew = state.last && state.last.entry_weights[i];
      setText(`#we-${o}`, ew === undefined || ew === null ? "" : `entry ${ew.toFixed(2)}`);
    });
    setText("#weight-sum", w.reduce((a, b) => a + b, 0).toFixed(2));
  }

  function buildPresets() {
    const box = $("#presets");
    for (const p of PRESETS) {
      const b = el("button", { type: "button", id: `preset-${p.id}`, "aria-pressed": "false" }, p.label);
      b.addEventListener("click", () => {
        const ctx = { ...NEUTRAL, ...(state.last ? state.last.context : {}) };
        postContext(p.set(ctx, !p.on(ctx)), p.label);
      });
      box.append(b);
    }
    const n = el("button", { type: "button", id: "preset-neutral", class: "neutral" }, "Neutral");
    n.addEventListener("click", () => postContext({ ...NEUTRAL }, "Neutral"));
    box.append(n);
  }

  async function postContext(ctx, label) {
    const r = await act(`Context "${label}"`, () => api("POST", "/api/v1/context", ctx));
    if (r) {
      state.requested = r.requested;
      state.editUntil = performance.now() + 500;
      renderSliders(r.requested);
    }
  }

  function renderPresets(ctx) {
    for (const p of PRESETS) {
      const b = $(`#preset-${p.id}`);
      const pressed = String(Boolean(p.on(ctx)));
      if (b.getAttribute("aria-pressed") !== pressed) b.setAttribute("aria-pressed", pressed);
    }
  }

  // --- the Pareto front (parallel coordinates) ------------------------------------------------
  // Drawn in CSS pixels (the viewBox follows the element's width), so text keeps its size at any width.
  const PC = { W: 760, H: 380, left: 78, right: 48, topA: 34, hA: 140, topB: 222, hB: 130 };

  async function loadPolicies() {
    try {
      const p = await api("GET", "/api/v1/policies");
      state.policies = p;
      state.archiveVersion = p.version;
      drawPareto();
      state.paretoLook = "";
      if (state.last) highlightPareto(state.last);
    } catch (e) {
      showError(`Policies: ${e.message}`);
    }
  }

  function axisX(i) { return PC.left + (i * (PC.W - PC.left - PC.right)) / (OBJ.length - 1); }

  function scales(entries) {
    const lo = OBJ.map((o) => Math.min(...entries.map((e) => e.objectives[o])));
    const hi = OBJ.map((o) => Math.max(...entries.map((e) => e.objectives[o])));
    const wmax = Math.max(0.2, ...entries.flatMap((e) => OBJ.map((o) => e.weights[o])));
    return { lo, hi, wmax };
  }

  function yObjective(s, i, v) {
    const span = s.hi[i] - s.lo[i];
    const t = span > 1e-12 ? (v - s.lo[i]) / span : 0.5;
    return PC.topA + PC.hA * (1 - t);
  }
  function yWeight(s, v) { return PC.topB + PC.hB * (1 - Math.min(1, v / s.wmax)); }
  const line = (pts) => pts.map(([x, y], i) => `${i ? "L" : "M"}${x.toFixed(1)},${y.toFixed(1)}`).join("");

  function drawPareto() {
    const svg = $("#pareto");
    const entries = state.policies.entries;
    PC.W = Math.max(560, Math.round(svg.getBoundingClientRect().width) || 760);
    svg.setAttribute("viewBox", `0 0 ${PC.W} ${PC.H}`);
    svg.replaceChildren();
    if (!entries.length) return;
    const s = scales(entries);
    state.scales = s;
    const axes = svgEl("g", { class: "axes" });
    OBJ.forEach((o, i) => {
      const x = axisX(i);
      axes.append(svgEl("line", { x1: x, x2: x, y1: PC.topA, y2: PC.topA + PC.hA }));
      axes.append(svgEl("line", { x1: x, x2: x, y1: PC.topB, y2: PC.topB + PC.hB }));
      const t = svgEl("text", { x, y: PC.topA - 12, class: "axis-label" });
      t.textContent = LABEL[o];
      axes.append(t);
      const hi = svgEl("text", { x: x + 4, y: PC.topA + 4, class: "tick" });
      hi.textContent = s.hi[i].toFixed(3);
      const lo = svgEl("text", { x: x + 4, y: PC.topA + PC.hA + 4, class: "tick" });
      lo.textContent = s.lo[i].toFixed(3);
      axes.append(hi, lo);
    });
    for (const [y, text] of [[PC.topA + PC.hA / 2, "predicted score"], [PC.topB + PC.hB / 2, "weights"]]) {
      const t = svgEl("text", { x: 14, y, class: "panel-label", transform: `rotate(-90 14 ${y})` });
      t.textContent = text;
      axes.append(t);
    }
    for (const [v, y] of [[s.wmax, PC.topB], [0, PC.topB + PC.hB]]) {
      const t = svgEl("text", { x: PC.left - 6, y: y + 4, class: "tick end" });
      t.textContent = v.toFixed(2);
      axes.append(t);
    }
    svg.append(axes);
    const lines = svgEl("g", { class: "entries" });
    const legend = $("#pareto-legend");
    legend.replaceChildren();
    entries.forEach((e, k) => {
      const color = `hsl(${Math.round((k * 360) / entries.length)} 45% 48%)`;
      const a = OBJ.map((o, i) => [axisX(i), yObjective(s, i, e.objectives[o])]);
      const b = OBJ.map((o, i) => [axisX(i), yWeight(s, e.weights[o])]);
      const g = svgEl("g", { class: "entry", "data-entry": e.id });
      g.style.setProperty("--c", color); // CSSOM, not a style attribute: the CSP forbids inline styles
      const title = svgEl("title");
      title.textContent = `${e.id}\n${OBJ.map((o) => `${LABEL[o]}: score ${e.objectives[o].toFixed(3)}, weight ${e.weights[o].toFixed(2)}`).join("\n")}`;
      g.append(title);
      for (const pts of [a, b]) {
        g.append(svgEl("path", { d: line(pts), class: "hit" }));
        g.append(svgEl("path", { d: line(pts), class: "vis" }));
      }
      g.addEventListener("click", () => pin(e.id));
      lines.append(g);
      const chip = el("button", { type: "button", class: "chip", "data-entry": e.id }, e.id);
      chip.style.setProperty("--c", color);
      chip.title = title.textContent;
      chip.addEventListener("click", () => pin(e.id));
      legend.append(chip);
    });
    svg.append(lines);
    svg.append(svgEl("path", { id: "requested-line", class: "requested", d: "" }));
    $("#pareto-caption").textContent = `${state.policies.archive} · ${entries.length} entries`;
  }

  function highlightPareto(m) {
    const svg = $("#pareto");
    for (const g of svg.querySelectorAll("g.entry")) {
      const id = g.dataset.entry;
      g.classList.toggle("active", id === m.entry);
      g.classList.toggle("pinned", id === m.pinned);
      if (id === m.entry && g.parentNode.lastChild !== g) g.parentNode.append(g); // draw the active one on top
    }
    for (const c of document.querySelectorAll("#pareto-legend .chip")) {
      c.classList.toggle("active", c.dataset.entry === m.entry);
      c.classList.toggle("pinned", c.dataset.entry === m.pinned);
    }
    const req = $("#requested-line");
    if (req && state.scales) req.setAttribute("d", line(m.requested.map((v, i) => [axisX(i), yWeight(state.scales, v)])));
  }

  async function pin(id) {
    if (!canOperate()) {
      showError(`Pin ${id}: signed in as a viewer; pinning needs an operator key`);
      return;
    }
    const r = await act(`Pin ${id}`, () => api("POST", `/api/v1/policies/${encodeURIComponent(id)}/pin`));
    if (r) $("#pareto-caption").textContent = `${state.policies.archive} · pinned ${id}`;
  }

  $("#unpin").addEventListener("click", () => act("Unpin", () => api("DELETE", "/api/v1/policies/pin")));

  // --- tick timing chart (log scale: compute ~ms, lateness ~us, the deadline at 50 ms) -------------
  function drawTiming() {
    const c = $("#timing");
    const ctx = c.getContext("2d");
    const dpr = window.devicePixelRatio || 1;
    const box = c.getBoundingClientRect();
    const W = Math.max(300, Math.round(box.width)) || 760, H = 220, L = 52, R = 10, T = 10, B = 22;
    if (c.width !== Math.round(W * dpr)) { c.width = Math.round(W * dpr); c.height = Math.round(H * dpr); }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    const last = state.samples.length ? state.samples[state.samples.length - 1][0] : 0;
    const x = (tick) => L + ((W - L - R) * (tick - (last - WINDOW))) / WINDOW;
    const y = (ms) => T + (H - T - B) * (1 - (Math.log10(Math.max(ms, 0.01)) + 2) / 4);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#64748b";
    ctx.strokeStyle = "#e2e8f0";
    ctx.lineWidth = 1;
    for (const [ms, label] of [[0.01, "10 µs"], [0.1, "0.1 ms"], [1, "1 ms"], [10, "10 ms"], [100, "100 ms"]]) {
      ctx.beginPath(); ctx.moveTo(L, y(ms)); ctx.lineTo(W - R, y(ms)); ctx.stroke();
      ctx.fillText(label, 4, y(ms) + 4);
    }
    ctx.fillText("← 30 s", L, H - 6);
    ctx.fillText("now", W - R - 22, H - 6);
    const period = state.last ? state.last.loop.period_ms : 50;
    ctx.strokeStyle = "#dc2626"; ctx.setLineDash([5, 4]);
    ctx.beginPath(); ctx.moveTo(L, y(period)); ctx.lineTo(W - R, y(period)); ctx.stroke();
    ctx.setLineDash([]);
    for (const [tick, iface, ms] of state.switches) {
      if (tick <= last - WINDOW) continue;
      ctx.strokeStyle = IFACE_COLOR[iface] || "#7c3aed";
      ctx.beginPath(); ctx.moveTo(x(tick), T); ctx.lineTo(x(tick), H - B); ctx.stroke();
      ctx.fillStyle = ctx.strokeStyle;
      ctx.beginPath(); ctx.arc(x(tick), y(ms), 3, 0, 2 * Math.PI); ctx.fill();
    }
    for (const [col, color] of [[1, "#2563eb"], [2, "#ea580c"]]) {
      ctx.strokeStyle = color;
      ctx.beginPath();
      state.samples.forEach((s, i) => (i ? ctx.lineTo(x(s[0]), y(s[col])) : ctx.moveTo(x(s[0]), y(s[col]))));
      ctx.stroke();
    }
  }

  function renderSwitches() {
    const list = $("#switch-list");
    const recent = state.switches.slice(-6).reverse();
    const key = recent.map((s) => s[0]).join(",");
    if (list.dataset.key === key) return;
    list.dataset.key = key;
    list.replaceChildren(...recent.map(([tick, iface, ms]) => {
      const li = el("li", {}, `tick ${tick} · ${iface} · ${ms.toFixed(1)} ms`);
      li.style.borderColor = IFACE_COLOR[iface] || "#7c3aed";
      return li;
    }));
    const ls = state.last && state.last.last_switch;
    if (ls) list.title = `last switch: ${ls.entry} via ${ls.interface}`;
  }

  // --- audit log ------------------------------------------------------------------------------
  function scheduleAudit(ms) {
    clearTimeout(state.auditTimer);
    state.auditTimer = setTimeout(refreshAudit, ms);
  }

  // Objects (a context) show only the fields that changed; everything else, shortened.
  function change(old, now) {
    const obj = (v) => v !== null && typeof v === "object" && !Array.isArray(v);
    if (obj(old) && obj(now)) {
      const keys = Object.keys(now).filter((k) => JSON.stringify(old[k]) !== JSON.stringify(now[k]));
      return keys.length ? keys.map((k) => `${k}: ${short(old[k])} → ${short(now[k])}`).join(", ") : "no change";
    }
    return `${short(old)} → ${short(now)}`;
  }

  const short = (v) => {
    if (v === null || v === undefined) return "–";
    const s = typeof v === "string" ? v : JSON.stringify(v, (k, x) => (typeof x === "number" ? Number(x.toFixed(3)) : x));
    return s.length > 70 ? `${s.slice(0, 67)}…` : s;
  };

  async function refreshAudit() {
    if (!state.key) return;
    try {
      const r = await api("GET", "/api/v1/audit?limit=25");
      const body = $("#audit tbody");
      body.replaceChildren(...r.records.map((a) => {
        const tr = el("tr", { class: `a-${a.action}` });
        tr.append(el("td", {}, new Date(a.ts).toLocaleTimeString()), el("td", {}, a.actor),
          el("td", {}, a.interface), el("td", {}, a.action), el("td", {}, change(a.old, a.new)));
        if (a.detail) tr.title = a.detail;
        return tr;
      }));
    } catch (e) {
      showError(`Audit log: ${e.message}`);
      if (e.status === 401) signOut(e.message);
      return;
    }
    scheduleAudit(10000); // and sooner after every change or switch
  }

  // --- start -----------------------------------------------------------------------------------
  buildPanels();
  buildSliders();
  buildPresets();
  $("#login-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    $("#login-error").textContent = "";
    signIn($("#api-key").value.trim());
  });
  $("#logout").addEventListener("click", () => signOut("Signed out."));
  let resizeTimer = null;
  window.addEventListener("resize", () => {
    clearTimeout(resizeTimer);
    resizeTimer = setTimeout(() => {
      if (!state.policies) return;
      drawPareto();
      state.paretoLook = "";
      drawTiming();
    }, 150);
  });
  const saved = sessionStorage.getItem(KEY_STORE);
  if (saved) signIn(saved);
  else showLogin();
})();
