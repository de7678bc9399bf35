// preterm-lung monitor: the bedside page (plain JS + canvas, no build step).
// The server sends a "hello" (layout, beds, mode), a "snapshot", then "frame"s
// (live) or "window"s (bag, one per seek).  Time on every axis is simulated time.
"use strict";

(function () {
  const COLORS = { p_ao_cmh2o: "#f4e04d", p_a_cmh2o: "#ff9f43", p_pl_cmh2o: "#48dbfb",
                   flow_ml_s: "#2ee59d", volume_ml: "#e8e8ff" };
  const TREND_COLORS = ["#e8e8ff", "#2ee59d", "#ff9f43", "#f4e04d"];
  const GAP_S = 0.3;          // blank band ahead of the sweep cursor
  const GAP_LINE_S = 0.25;    // samples further apart than this are not joined (lost ones)
  const TREND_MAX = 4096;

  const params = new URLSearchParams(location.search);
  const state = {
    layout: null, mode: "", controls: false, ranges: {}, beds: {}, ws: null, token: "",
    fps: 0, refreshHz: 0, frames: 0, connected: false, replies: [], bag: null, seekBusy: false,
    seekWanted: null, seq: 0,
  };
  state.token = params.get("token") || "";
  if (params.has("token")) {  // keep the token out of the address bar and history
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + (rest ? "?" + rest : ""));
  }
  // what the tests (and curious users) can read
  const api = window.monitor = {
    // fps: frames per second in which the page redrew its canvases (a redraw happens only
    // when something new arrived, so at most the server's frame rate); refreshHz: the
    // browser's animation frames per second (requestAnimationFrame)
    get fps() { return state.fps; }, get refreshHz() { return state.refreshHz; },
    get frames() { return state.frames; },
    get connected() { return state.connected; }, get mode() { return state.mode; },
    get replies() { return state.replies.slice(); }, get bag() { return state.bag; },
    beds() {
      const out = {};
      for (const [ns, b] of Object.entries(state.beds)) {
        out[ns] = { lastT: b.lastT, samples: b.t.length, breath: b.breath, device: b.device,
                    alarms: b.alarms.map((a) => a.id), status: b.status,
                    frozen: b.frozen, draws: b.draws };
      }
      return out;
    },
    seek(t) { requestSeek(t); },
  };

  const $ = (id) => document.getElementById(id);
  const el = (tag, cls, text) => {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  };
  const fmt = (v, digits) => (v === null || v === undefined || Number.isNaN(v)) ? "–"
    : (typeof v === "boolean" ? (v ? "yes" : "no") : Number(v).toFixed(digits));

  function numericDigits(key) {
    if (key === "f_rec_ei" || key === "volume_loss_fraction") return 3;
    if (key === "breath_index") return 0;
    if (key === "minute_ventilation_ml_min" || key === "larynx_resistance_cmh2o_s_l") return 0;
    if (key === "imposed_wob_j_per_l") return 3;
    return 2;
  }

  // ------------------------------------------------------------------ bed
  class Bed {
    constructor(ns, title) {
      this.ns = ns; this.t = []; this.v = {}; this.lastT = null; this.breath = null;
      this.device = null;
      this.trend = []; this.trendDirty = true; this.alarms = []; this.alarmKey = "";
      this.dirty = true;  // the waveform canvas needs a redraw
      this.draws = 0;
      this.status = {}; this.frozen = false; this.ranges = {};
      for (const tr of state.layout.traces) this.v[tr.key] = [];
      const root = this.root = el("section", "bed");
      root.dataset.bed = ns;
      const head = el("div", "bed-head");
      head.append(el("span", "bed-name", title || ns));
      this.statusEl = el("span", "bed-status");
      head.append(this.statusEl);
      this.alarmsEl = el("div", "alarms");
      head.append(this.alarmsEl);
      const freeze = el("button", "freeze", "freeze");
      freeze.title = "freeze the drawing (the patient keeps running)";
      freeze.addEventListener("click", () => {
        this.frozen = !this.frozen; freeze.textContent = this.frozen ? "unfreeze" : "freeze";
      });
      if (state.mode === "live") head.append(freeze);
      root.append(head);
      const body = el("div", "bed-body");
      const left = el("div");
      this.canvas = el("canvas", "waves");
      left.append(this.canvas);
      this.trendCanvas = el("canvas", "trends");
      left.append(this.trendCanvas);
      body.append(left);
      this.numEls = {};
      const nums = el("div", "numerics");
      for (const n of state.layout.numerics) {
        const box = el("div", "num"); box.dataset.key = n.key;
        box.append(el("div", "label", n.label));
        const val = el("span", "value", "–");
        box.append(val); box.append(el("span", "unit", n.unit));
        nums.append(box);
        this.numEls[n.key] = { box, val };
      }
      const cpapBox = el("div", "num"); cpapBox.dataset.key = "applied_cpap";
      cpapBox.append(el("div", "label", "CPAP applied (now)"));
      this.cpapNow = el("span", "value", "–");
      cpapBox.append(this.cpapNow); cpapBox.append(el("span", "unit", "cmH2O"));
      nums.append(cpapBox);
      // what the CPAP device measures (device_breath), shown once a sensor node publishes it
      this.devEls = {};
      this.devHead = el("div", "num-head", "measured by the device");
      this.devHead.hidden = true;
      nums.append(this.devHead);
      for (const n of state.layout.device || []) {
        const box = el("div", "num device"); box.dataset.device = n.key; box.hidden = true;
        box.append(el("div", "label", n.label + " (device)"));
        const val = el("span", "value", "–");
        box.append(val); box.append(el("span", "unit", n.unit));
        nums.append(box);
        this.devEls[n.key] = { box, val };
      }
      body.append(nums);
      root.append(body);
      if (state.controls && state.mode === "live") root.append(this.controlsPanel());
      $("beds").append(root);
      $("empty").hidden = true;
    }

    controlsPanel() {
      const box = el("div", "controls");
      const input = (cls, value, step) => {
        const i = el("input", cls); i.type = "number"; i.value = value; i.step = step;
        return i;
      };
      const cpap = input("cpap", "5", "0.5");
      const lar = input("larynx", "20", "10");
      const token = el("input", "token"); token.type = "password"; token.value = state.token;
      token.placeholder = "control token"; token.autocomplete = "off";
      this.reply = el("span", "reply");
      const button = (text, action, value) => {
        const b = el("button", "btn-" + action, text);
        b.addEventListener("click", () => sendControl(this, action, value ? value() : null,
                                                      token.value));
        return b;
      };
      box.append(el("span", "dim", "CPAP"), cpap, el("span", "dim", "cmH2O"),
                 button("set CPAP", "cpap", () => Number(cpap.value)),
                 el("span", "dim", "R_larynx"), lar, el("span", "dim", "cmH2O s/L"),
                 button("set R_larynx", "larynx", () => Number(lar.value)),
                 button("pause", "pause"), button("resume", "resume"), button("reset", "reset"),
                 token, this.reply);
      return box;
    }

    addSamples(s, replace) {
      if (replace) { this.t = []; for (const k in this.v) this.v[k] = []; this.dirty = true; }
      if (!s || !s.t || !s.t.length) return;
      if (this.frozen) return;
      this.dirty = true;
      const t0 = s.t[0];
      if (this.lastT !== null && t0 < this.lastT - 1e-6 && !replace) {  // time went back
        this.t = []; for (const k in this.v) this.v[k] = [];
      }
      for (let i = 0; i < s.t.length; i++) this.t.push(s.t[i]);
      for (const k in this.v) {
        const src = s[k] || [];
        const dst = this.v[k];
        for (let i = 0; i < s.t.length; i++) dst.push(src[i]);
      }
      this.lastT = this.t[this.t.length - 1];
      const start = this.lastT - state.layout.window_s;
      let cut = 0;
      while (cut < this.t.length && this.t[cut] < start) cut++;
      if (cut > 0) {
        this.t.splice(0, cut);
        for (const k in this.v) this.v[k].splice(0, cut);
      }
    }

    setBreath(b) {
      this.breath = b;
      for (const n of state.layout.numerics) {
        const ref = this.numEls[n.key];
        ref.val.textContent = b ? fmt(b[n.key], numericDigits(n.key)) : "–";
        ref.box.classList.remove("warn", "bad");
      }
      if (b && b.f_rec_ei !== null && b.f_rec_ei !== undefined) {
        const levels = state.layout.frec_levels;
        const box = this.numEls.f_rec_ei.box;
        if (b.f_rec_ei < levels[levels.length - 1]) box.classList.add("bad");
        else if (b.f_rec_ei < levels[0]) box.classList.add("warn");
      }
    }

    setDevice(d) {
      this.device = d;
      this.devHead.hidden = !d;
      for (const n of state.layout.device || []) {
        const ref = this.devEls[n.key];
        ref.box.hidden = !d;
        ref.val.textContent = d ? fmt(d[n.key], numericDigits(n.key)) : "–";
      }
    }

    addTrend(points, replace) {
      if (replace) { this.trend = []; this.trendDirty = true; }
      if (!points || !points.length) return;
      for (const p of points) this.trend.push(p);
      if (this.trend.length > TREND_MAX) this.trend = this.trend.filter((_, i) => i % 2 === 0);
      this.trendDirty = true;
    }

    setStatus(st) {
      if (!st) return;
      this.status = st;
      const alarms = st.alarms || [];
      const key = JSON.stringify(alarms);
      if (key !== this.alarmKey) {
        this.alarmKey = key; this.alarms = alarms;
        this.alarmsEl.replaceChildren(...alarms.map((a) => {
          const e = el("span", "alarm " + a.level, a.text); e.dataset.alarm = a.id; return e;
        }));
      }
      const parts = [];
      if (st.sim_time_s !== null && st.sim_time_s !== undefined) {
        parts.push("t " + fmt(st.sim_time_s, 1) + " s (" + fmt(st.sim_time_s / 3600, 3) + " h)");
      }
      if (st.achieved_real_time_factor !== null && st.achieved_real_time_factor !== undefined) {
        parts.push(fmt(st.achieved_real_time_factor, 1) + "x");
      }
      if (st.paused) parts.push("paused");
      this.statusEl.textContent = parts.join(" · ");
      const now = st.cpap_pressure_cmh2o;
      const last = this.v.p_ao_cmh2o.length ? this.v.p_ao_cmh2o[this.v.p_ao_cmh2o.length - 1]
        : null;
      this.cpapNow.textContent = fmt(last !== null ? last : now, 2);
    }

    // ------------------------------------------------------------- drawing
    fit(canvas) {
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(100, Math.floor(canvas.clientWidth * dpr));
      const h = Math.max(50, Math.floor(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      return [w, h, dpr];
    }

    range(key) {
      const vals = this.v[key];
      let lo = Infinity, hi = -Infinity;
      for (let i = 0; i < vals.length; i++) {
        const x = vals[i];
        if (x === null) continue;
        if (x < lo) lo = x;
        if (x > hi) hi = x;
      }
      if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
      const minSpan = key === "flow_ml_s" ? 10 : key === "volume_ml" ? 2 : 1;
      if (hi - lo < minSpan) { const mid = (hi + lo) / 2; lo = mid - minSpan / 2; hi = mid + minSpan / 2; }
      const prev = this.ranges[key];
      const pad = (hi - lo) * 0.1;
      let r = [lo - pad, hi + pad];
      if (prev) {  // grow at once, shrink slowly: a steady picture
        r = [Math.min(r[0], prev[0] + (r[0] - prev[0]) * 0.05),
             Math.max(r[1], prev[1] + (r[1] - prev[1]) * 0.05)];
      }
      this.ranges[key] = r;
      return r;
    }

    draw() {
      this.dirty = false; this.draws++;
      const ctx = this.canvas.getContext("2d");
      const [w, h, dpr] = this.fit(this.canvas);
      ctx.fillStyle = "#000"; ctx.fillRect(0, 0, w, h);
      const traces = state.layout.traces;
      const laneH = h / traces.length;
      const W = state.layout.window_s;
      const labelW = 92 * dpr;
      const plotW = w - labelW;
      ctx.font = (12 * dpr) + "px sans-serif";
      ctx.lineWidth = 1.5 * dpr;
      const n = this.t.length;
      const now = this.lastT;
      const sweep = state.mode === "live";
      traces.forEach((tr, lane) => {
        const top = lane * laneH;
        const [lo, hi] = this.range(tr.key);
        const y = (x) => top + laneH - 4 * dpr - (x - lo) / (hi - lo) * (laneH - 8 * dpr);
        ctx.strokeStyle = "#1d2a36"; ctx.beginPath();
        ctx.moveTo(0, top + laneH - 0.5); ctx.lineTo(w, top + laneH - 0.5); ctx.stroke();
        if (lo < 0 && hi > 0) {
          ctx.strokeStyle = "#24323f"; ctx.setLineDash([4 * dpr, 4 * dpr]); ctx.beginPath();
          ctx.moveTo(labelW, y(0)); ctx.lineTo(w, y(0)); ctx.stroke(); ctx.setLineDash([]);
        }
        const color = COLORS[tr.key] || "#ccc";
        ctx.fillStyle = color;
        ctx.fillText(tr.label, 6 * dpr, top + 16 * dpr);
        ctx.fillStyle = "#7d8b97";
        ctx.fillText(tr.unit, 6 * dpr, top + 30 * dpr);
        ctx.fillText("↑ " + hi.toFixed(1), 6 * dpr, top + 44 * dpr);
        ctx.fillText("↓ " + lo.toFixed(1), 6 * dpr, top + laneH - 6 * dpr);
        const vals = this.v[tr.key];
        if (n) {
          ctx.fillStyle = color;
          ctx.font = "bold " + (15 * dpr) + "px sans-serif";
          const last = vals[n - 1];
          ctx.fillText(last === null ? "–" : last.toFixed(1), 50 * dpr, top + 16 * dpr);
          ctx.font = (12 * dpr) + "px sans-serif";
        }
        ctx.strokeStyle = color; ctx.beginPath();
        let prevX = null, prevT = null;
        const gapS = n > 1 ? Math.max(GAP_LINE_S, 4 * (this.t[n - 1] - this.t[0]) / (n - 1))
          : GAP_LINE_S;
        for (let i = 0; i < n; i++) {
          const t = this.t[i];
          const gap = prevT !== null && t - prevT > gapS;  // samples missing: no line
          prevT = t;
          if (sweep && t < now - W + GAP_S) continue;
          const frac = sweep ? (((t % W) + W) % W) / W : (t - (now - W)) / W;
          const x = labelW + frac * plotW;
          const val = vals[i];
          if (val === null) { prevX = null; continue; }
          const yy = y(val);
          if (prevX === null || x < prevX || gap) ctx.moveTo(x, yy); else ctx.lineTo(x, yy);
          prevX = x;
        }
        ctx.stroke();
      });
      if (n && sweep) {  // the sweep cursor
        const x = labelW + (((now % W) + W) % W) / W * plotW;
        ctx.strokeStyle = "rgba(255,255,255,.35)"; ctx.lineWidth = 1 * dpr;
        ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, h); ctx.stroke();
      }
      ctx.fillStyle = "#7d8b97";
      ctx.fillText(W.toFixed(0) + " s of simulated time" + (sweep ? " (sweep)" : ""),
                   w - 210 * dpr, h - 6 * dpr);
      if (this.trendDirty) { this.drawTrend(); this.trendDirty = false; }
    }

    drawTrend() {
      const ctx = this.trendCanvas.getContext("2d");
      const [w, h, dpr] = this.fit(this.trendCanvas);
      ctx.fillStyle = "#000"; ctx.fillRect(0, 0, w, h);
      const trends = state.layout.trends;
      const pts = this.trend;
      const labelW = 92 * dpr;
      const laneH = h / trends.length;
      ctx.font = (11 * dpr) + "px sans-serif";
      if (!pts.length) {
        ctx.fillStyle = "#7d8b97"; ctx.fillText("trends: no breath yet", 6 * dpr, 14 * dpr);
        return;
      }
      const t0 = pts[0][0], t1 = Math.max(pts[pts.length - 1][0], t0 + 1e-6);
      trends.forEach((tr, lane) => {
        const top = lane * laneH;
        let lo = Infinity, hi = -Infinity;
        for (const p of pts) {
          const x = p[lane + 1];
          if (x === null) continue;
          if (x < lo) lo = x; if (x > hi) hi = x;
        }
        if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
        if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
        ctx.fillStyle = TREND_COLORS[lane];
        ctx.fillText(tr.label + " " + (tr.unit || ""), 6 * dpr, top + 12 * dpr);
        ctx.fillStyle = "#7d8b97";
        ctx.fillText(lo.toFixed(2) + "–" + hi.toFixed(2), 6 * dpr, top + 25 * dpr);
        ctx.strokeStyle = "#1d2a36"; ctx.lineWidth = 1;
        ctx.beginPath(); ctx.moveTo(0, top + laneH - 0.5); ctx.lineTo(w, top + laneH - 0.5);
        ctx.stroke();
        ctx.strokeStyle = TREND_COLORS[lane]; ctx.lineWidth = 1.2 * dpr; ctx.beginPath();
        let started = false;
        for (const p of pts) {
          const v = p[lane + 1];
          if (v === null) { started = false; continue; }
          const x = labelW + (p[0] - t0) / (t1 - t0) * (w - labelW - 4 * dpr);
          const yy = top + laneH - 3 * dpr - (v - lo) / (hi - lo) * (laneH - 6 * dpr);
          if (!started) { ctx.moveTo(x, yy); started = true; } else ctx.lineTo(x, yy);
        }
        ctx.stroke();
      });
      ctx.fillStyle = "#7d8b97";
      ctx.fillText((t0 / 3600).toFixed(2) + " h", labelW, h - 3 * dpr);
      ctx.fillText((t1 / 3600).toFixed(2) + " h", w - 50 * dpr, h - 3 * dpr);
    }
  }

  // ------------------------------------------------------------ messages
  function bed(ns, title) {
    if (!state.beds[ns]) state.beds[ns] = new Bed(ns, title);
    return state.beds[ns];
  }

  function applyBed(ns, data, replace) {
    const b = bed(ns);
    const epoch = data.status ? data.status.epoch : undefined;
    if (epoch !== undefined && b.epoch !== undefined && epoch !== b.epoch) {
      // a new patient in this namespace (its simulated time started again)
      b.addSamples(null, true); b.addTrend([], true); b.setBreath(null); b.setDevice(null);
    }
    if (epoch !== undefined) b.epoch = epoch;
    b.addSamples(data.samples, replace);
    if (data.breath !== undefined && data.breath !== null) b.setBreath(data.breath);
    if (data.device !== undefined && data.device !== null) b.setDevice(data.device);
    if (data.trend) b.addTrend(data.trend, replace);
    b.setStatus(data.status);
  }

  function onHello(msg) {
    state.layout = msg.layout; state.mode = msg.mode; state.controls = !!msg.controls;
    state.ranges = msg.ranges || {};
    $("mode").textContent = msg.mode === "bag" ? "recording" :
      (msg.controls ? "live · controls on" : "live");
    $("beds").replaceChildren(); state.beds = {};
    $("fps").hidden = msg.mode === "bag";  // a recording redraws only when moved
    if (msg.mode === "bag") {
      state.bag = msg.bag;
      $("bag-bar").hidden = false;
      $("bag-name").textContent = msg.bag.bag.replace(/\/+$/, "").split("/").pop();
      $("bag-name").title = msg.bag.bag;
      $("bag-breaths").textContent = String(msg.bag.breaths);
      $("bag-ttf").textContent = msg.bag.ttf_hours === null ? "no failure" :
        msg.bag.ttf_hours.toFixed(4) + " h" + (msg.bag.ttf_uncertain ? " (uncertain)" : "");
      $("bag-hours").textContent = msg.bag.simulated_hours.toFixed(3) + " h";
      const s = $("bag-slider");
      s.min = msg.bag.start_s; s.max = msg.bag.end_s; s.step = 0.01;
      const b = bed("bag", "recording");
      b.addTrend(msg.bag.trend, true);
    } else {
      for (const ns of msg.beds) bed(ns);
      $("empty").hidden = msg.beds.length > 0;
    }
  }

  function onWindow(msg) {
    const b = bed("bag", "recording");
    b.lastT = msg.t_s;
    b.addSamples(msg.samples, true);
    b.lastT = msg.t_s;
    b.setBreath(msg.breath);
    b.setDevice(msg.device || null);
    b.setStatus(msg.status);
    $("bag-time").textContent = fmt(msg.t_s, 2) + " s (" + fmt(msg.t_s / 3600, 4) + " h)" +
      (msg.breath ? " · breath " + msg.breath.breaths_so_far + " of " + state.bag.breaths : "");
    if (state.seekWanted === null) $("bag-slider").value = msg.t_s;
  }

  function onMessage(ev) {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "hello") onHello(msg);
    else if (msg.type === "snapshot") {
      if (msg.window) onWindow(msg.window);
      for (const [ns, d] of Object.entries(msg.beds || {})) applyBed(ns, d, true);
    } else if (msg.type === "frame") {
      for (const [ns, d] of Object.entries(msg.beds || {})) applyBed(ns, d, false);
      if (Object.keys(msg.beds || {}).length) $("empty").hidden = true;
    } else if (msg.type === "window") {
      state.seekBusy = false;
      onWindow(msg);
      if (state.seekWanted !== null) { const t = state.seekWanted; state.seekWanted = null; requestSeek(t); }
    } else if (msg.type === "control_reply") {
      state.replies.push(msg);
      const b = Object.values(state.beds).find((x) => x.reply && x.pendingId === msg.id);
      for (const x of Object.values(state.beds)) {
        if (!x.reply || (b && x !== b)) continue;
        x.reply.textContent = msg.message;
        x.reply.classList.toggle("refused", !msg.ok);
      }
    } else if (msg.type === "error") {
      state.replies.push(msg);
    }
  }

  function send(obj) {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) {
      state.ws.send(JSON.stringify(obj));
      return true;
    }
    return false;
  }

  function sendControl(b, action, value, token) {
    const id = ++state.seq;
    b.pendingId = id;
    b.reply.textContent = "sending " + action + "…"; b.reply.classList.remove("refused");
    const msg = { type: "control", id, bed: b.ns, action, token };
    if (value !== null && value !== undefined) msg.value = value;
    if (!send(msg)) { b.reply.textContent = "not connected"; }
  }

  function requestSeek(t) {
    if (state.seekBusy) { state.seekWanted = t; return; }
    state.seekBusy = send({ type: "seek", t_s: Number(t), seq: ++state.seq });
  }

  $("bag-slider").addEventListener("input", (e) => requestSeek(e.target.value));

  function connect() {
    const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") +
                             location.host + "/ws");
    state.ws = ws;
    ws.onopen = () => {
      state.connected = true; $("conn").textContent = "connected";
      $("conn").className = "chip conn-ok";
    };
    ws.onmessage = onMessage;
    ws.onclose = () => {
      state.connected = false; state.seekBusy = false;
      $("conn").textContent = "disconnected: retrying"; $("conn").className = "chip conn-wait";
      setTimeout(connect, 1000);
    };
  }

  // --------------------------------------------------------------- frames
  // a canvas is redrawn only when its bed got something new (or the window was resized):
  // the browser refreshes at ~60 Hz, the data comes at the server's frame rate
  window.addEventListener("resize", () => {
    for (const b of Object.values(state.beds)) { b.dirty = true; b.trendDirty = true; }
  });
  let fpsCount = 0, refreshCount = 0, fpsT = performance.now();
  function tick(now) {
    let drew = false;
    for (const b of Object.values(state.beds)) {
      if (b.dirty || b.trendDirty) { b.draw(); drew = true; }
    }
    if (drew) { state.frames++; fpsCount++; }
    refreshCount++;
    if (now - fpsT >= 1000) {
      state.fps = fpsCount * 1000 / (now - fpsT);
      state.refreshHz = refreshCount * 1000 / (now - fpsT);
      fpsCount = 0; refreshCount = 0; fpsT = now;
      $("fps").textContent = state.fps.toFixed(0) + " fps";
    }
    requestAnimationFrame(tick);
  }
  connect();
  requestAnimationFrame(tick);
})();
