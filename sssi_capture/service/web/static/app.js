// sssi live view: one WebSocket for what the daemon says (JSON batches, then a JPEG after each
// "preview"), POSTs for what the page asks. Nothing is loaded from anywhere else.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const MAX_FRAMES = 20000;
  // What the page shows, also read by the tests and the benchmark.
  const view = window.sssiView = {
    state: "unknown", statesSeen: [], wsOpen: false, hello: 0, previews: [], shownSeq: -1, frames: [], progress: null,
    exposure: null, result: null, errors: [], refused: null, jsErrors: [],
  };
  let ws = null, backoff = 500, pendingPreview = null, renderQueued = false, lastPlot = 0, lastCharts = 0;

  // ------------------------------------------------------------------ messages
  // conn: a word about the link to the daemon, taken back once the daemon is heard from again
  function message(text, kind, conn) {
    const m = $("message");
    m.textContent = text;
    m.className = kind || "";
    m.hidden = !text;
    m.dataset.conn = conn ? "1" : "";
  }

  async function api(path, body) {
    const opts = body === undefined ? {credentials: "same-origin"} :
      {method: "POST", credentials: "same-origin", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)};
    const r = await fetch(path, opts);
    let j = null;
    try { j = await r.json(); } catch (e) { /* not JSON */ }
    if (!r.ok) throw new Error((j && j.error && j.error.message) || `${r.status} ${r.statusText}`);
    return j;
  }

  // ------------------------------------------------------------------ the socket
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.binaryType = "blob";
    ws.onopen = () => { backoff = 500; view.wsOpen = true; $("link").textContent = "live"; };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onBatch(JSON.parse(ev.data));
      else onPreview(ev.data);
    };
    ws.onclose = async () => {
      view.wsOpen = false;
      $("link").textContent = "reconnecting…";
      try {
        await api("/api/state");
      } catch (e) {  // refused (token) or the daemon is gone (fetch's TypeError: no server there)
        const gone = e instanceof TypeError;
        view.refused = gone ? null : e.message;
        if (gone) message("the daemon's page is not answering (the daemon stopped or is restarting): reconnecting…", "info", true);
        else message(e.message);
      }
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 10000);
    };
  }

  function onBatch(items) {
    for (const m of items) {
      try { onMessage(m); } catch (e) {  // one message the page cannot show does not lose the others
        view.jsErrors.push(`${m.type}: ${e}`);
        console.error(e);
      }
    }
    queueRender();
  }

  function onMessage(m) {
    {
      switch (m.type) {
        case "hello":
          view.hello += 1;
          view.state = m.state;
          view.exposure = m.exposure;
          view.progress = m.progress;
          view.frames = m.frames;
          view.errors = m.errors;
          if (m.result) showResult(m.result);
          if (!m.daemon_reachable) message("the daemon is not answering yet", "info", true);
          else if ($("message").dataset.conn) message("");
          break;
        case "state":  // sent only when the daemon answered: a word that it did not is stale
          if ($("message").dataset.conn) message("");
          view.state = m.state;
          if (!view.statesSeen.includes(m.state)) view.statesSeen.push(m.state);
          break;
        case "exposure_started":
          view.exposure = m; view.frames = []; view.progress = null; view.errors = []; view.shownSeq = -1;
          message(`exposing ${m.name}`, "info");
          break;
        case "frame":
          view.frames.push(m);
          if (view.frames.length > MAX_FRAMES) view.frames.splice(0, view.frames.length - MAX_FRAMES);
          break;
        case "progress": view.progress = m; break;
        case "preview": pendingPreview = m; break;
        case "closing": view.state = "closing"; break;
        case "writing": view.state = "writing"; break;
        case "error":
          view.errors.push(m);
          if (m.final || m.code === "stage_failed") message(m.message);
          break;
        case "result":
          showResult(m);
          loadResults();
          message(`${m.name}: ${m.partial ? "partial result (" + why(m) + ")" : "done"}`, "info");
          break;
      }
    }
  }

  // The JPEG is decoded once (off the page's thread) and drawn on the picture's canvas.
  function onPreview(blob) {
    const meta = pendingPreview || {seq: -1, t_unix_s: null, bytes: blob.size};
    pendingPreview = null;
    createImageBitmap(blob).then((bmp) => {
      if (meta.seq !== -1 && meta.seq < view.shownSeq) { bmp.close(); return; }  // decoded late
      const live = $("live");
      if (live.width !== bmp.width || live.height !== bmp.height) { live.width = bmp.width; live.height = bmp.height; }
      live.getContext("2d").drawImage(bmp, 0, 0);
      live.hidden = false;
      $("nopicture").hidden = true;
      const mean = histogram(bmp);
      bmp.close();
      requestAnimationFrame(() => {
        view.shownSeq = meta.seq;
        live.dataset.seq = String(meta.seq);
        view.previews.push({seq: meta.seq, shown_unix_ms: performance.timeOrigin + performance.now(),
                            published_unix_s: meta.t_unix_s, bytes: blob.size, mean: mean, state: view.state});
        if (view.previews.length > 2000) view.previews.shift();
      });
    }).catch(() => {});
  }

  // ------------------------------------------------------------------ drawing
  // Text, table and plots at most RENDER_MS apart (the picture itself is shown as soon as it is
  // decoded): a page drawing at the screen's rate would take CPU from the stacking on a small machine.
  const RENDER_MS = 400, CHARTS_MS = 1000, TABLE_ROWS = 40;
  function queueRender() {
    if (renderQueued) return;
    renderQueued = true;
    const wait = Math.max(0, lastPlot + RENDER_MS - performance.now());
    setTimeout(() => requestAnimationFrame(render), wait);
  }

  const fmt = (v, d) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));
  // The DOM is touched only where something changed: each change costs a repaint.
  function setText(id, text) { const el = $(id); if (el.textContent !== text) el.textContent = text; }
  function setAttr(el, key, value) { if (el[key] !== value) el[key] = value; }
  let drawnFrames = -1, drawnFirst = null, tableFirst;

  function render() {
    renderQueued = false;
    const st = $("state");
    setText("state", view.state);
    if (st.dataset.state !== view.state) st.dataset.state = view.state;
    const busy = view.state !== "idle";
    setAttr($("start"), "disabled", busy);
    setAttr($("abort"), "disabled", !busy || view.state === "writing" || view.state === "saving");  // a save is not aborted
    // Stop ends a live session (no length: what is stacked is the complete result); a fixed length
    // stopped early is short of what was asked (n_frames: partial), which Abort says plainly.
    const live = !!view.exposure && view.exposure.n_frames == null && view.exposure.total_s == null;
    setAttr($("stop"), "disabled", view.state !== "exposing" || !live);
    const p = view.progress;
    setText("frames", p ? (p.expected ? `${p.frames} / ${p.expected}` : `${p.frames}`) : "–");
    setText("accepted", p ? `${p.accepted}` : "–");
    setText("integrated", p ? `${fmt(p.integrated_s, 3)} s` : "–");
    setText("eta", live && busy ? "live" : (p && p.eta_s !== null && busy ? `${fmt(p.eta_s, 1)} s` : "–"));
    // A live session has no end to measure against: the bar runs full, striped, while it lasts.
    const width = p && p.expected ? `${Math.min(100, Math.floor(100 * p.frames / p.expected))}%` :
      (busy && !live ? "0%" : "100%");
    if ($("bar").style.width !== width) $("bar").style.width = width;
    if ($("bar").classList.contains("live") !== (live && busy)) $("bar").classList.toggle("live", live && busy);
    lastPlot = performance.now();
    const first = view.frames.length ? view.frames[0] : null;
    table(first !== tableFirst);
    tableFirst = first;
    if (view.frames.length !== drawnFrames || first !== drawnFirst) {
      if (lastPlot - lastCharts >= CHARTS_MS || !busy) {
        lastCharts = lastPlot;
        drawnFrames = view.frames.length;
        drawnFirst = first;
        plots();
      } else {
        queueRender();  // the plots' turn comes
      }
    }
  }

  // New reports go on top; the table is rebuilt only for a new exposure.
  let tabled = null;
  function table(rebuild) {
    const body = $("reports").tBodies[0];
    const fr = view.frames;
    if (rebuild || tabled === null) {
      body.replaceChildren(); tabled = null;
      // star-quality columns: for a star field, known from its frames
      $("reports").classList.toggle("stars", fr.some((f) => f.stars !== undefined && f.stars !== null));
    }
    const lastSeq = tabled === null ? -Infinity : tabled;
    const fresh = [];
    for (let i = fr.length - 1; i >= 0 && fresh.length < TABLE_ROWS && fr[i].seq > lastSeq; i--) fresh.push(fr[i]);
    if (!fresh.length) return;
    tabled = fresh[0].seq;
    if (fresh.some((f) => f.stars !== undefined && f.stars !== null)) $("reports").classList.add("stars");
    const t0 = fr.length && fr[0].t_start_s !== null ? fr[0].t_start_s : 0;
    body.prepend(...fresh.map((f) => {
      const tr = document.createElement("tr");
      const cells = [f.seq, f.t_start_s === null ? "–" : fmt(f.t_start_s - t0, 3),
        f.accepted ? "accepted" : `rejected: ${f.reason}${f.detail ? " (" + f.detail + ")" : ""}`,
        fmt(f.shift_px, 2), fmt(f.rotation_deg, 3), fmt(f.correlation, 3),
        f.stars === undefined || f.stars === null ? "–" : `${f.stars}`, fmt(f.fwhm_px, 2)];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        td.textContent = c;
        if (i === 2) td.className = f.accepted ? "ok" : "bad";
        if (i >= 6) td.className = "star";
        tr.appendChild(td);
      });
      return tr;
    }));
    while (body.rows.length > TABLE_ROWS) body.deleteRow(-1);
  }

  function sized(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(50, Math.round(canvas.clientWidth * dpr)), h = Math.max(30, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const g = canvas.getContext("2d");
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.clearRect(0, 0, w, h);
    return [g, w, h, dpr];
  }

  function plot(canvas, series, fixedY) {
    const [g, w, h, dpr] = sized(canvas);
    const pts = series.flatMap((s) => s.points);
    if (!pts.length) return;
    let [x0, x1] = [Math.min(...pts.map((p) => p[0])), Math.max(...pts.map((p) => p[0]))];
    let [y0, y1] = fixedY || [Math.min(...pts.map((p) => p[1])), Math.max(...pts.map((p) => p[1]))];
    if (x1 - x0 < 1e-9) x1 = x0 + 1;
    if (y1 - y0 < 1e-9) { y0 -= 0.5; y1 += 0.5; }
    const pad = 4 * dpr, left = 34 * dpr;
    const X = (x) => left + (x - x0) / (x1 - x0) * (w - left - pad);
    const Y = (y) => h - pad - (y - y0) / (y1 - y0) * (h - 2 * pad);
    g.font = `${10 * dpr}px system-ui, sans-serif`;
    g.fillStyle = "#9aa3ad";
    g.fillText(y1.toFixed(2), 2, pad + 8 * dpr);
    g.fillText(y0.toFixed(2), 2, h - pad);
    g.strokeStyle = "#2c333b";
    g.beginPath(); g.moveTo(left, Y(Math.max(y0, Math.min(y1, 0)))); g.lineTo(w - pad, Y(Math.max(y0, Math.min(y1, 0)))); g.stroke();
    for (const s of series) {
      g.strokeStyle = s.color; g.lineWidth = 1.5 * dpr;
      g.beginPath();
      s.points.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1]))));
      g.stroke();
    }
    g.fillStyle = "#ff6b6b";
    for (const p of series[0].rejected || []) g.fillRect(X(p) - 2 * dpr, h - pad - 4 * dpr, 4 * dpr, 4 * dpr);
  }

  function plots() {
    const all = view.frames, step = Math.max(1, Math.ceil(all.length / 600));
    const fr = step === 1 ? all : all.filter((f, i) => i % step === 0 || !f.accepted || i === all.length - 1);
    const t = (f, i) => (f.t_start_s === null ? i : f.t_start_s - (fr[0].t_start_s || 0));
    const ok = fr.map((f, i) => [f, i]).filter(([f]) => f.accepted && f.shift_xy_px);
    plot($("trajectory"), [
      {color: "#4ea1ff", points: ok.map(([f, i]) => [t(f, i), f.shift_xy_px[0]]),
       rejected: fr.map((f, i) => [f, i]).filter(([f]) => !f.accepted).map(([f, i]) => t(f, i))},
      {color: "#ffb347", points: ok.map(([f, i]) => [t(f, i), f.shift_xy_px[1]])},
    ]);
    plot($("correlation"), [{color: "#54c47a", points: fr.map((f, i) => [f, i]).filter(([f]) => f.correlation !== null)
      .map(([f, i]) => [t(f, i), f.correlation])}], [Math.min(0.5, ...fr.map((f) => f.correlation ?? 1)), 1]);
  }

  // A histogram of the picture (the sRGB preview, as a camera's screen shows it); returns its mean level.
  const scratch = document.createElement("canvas");
  function histogram(img) {
    const sw = 160, sh = Math.max(1, Math.round(160 * img.height / Math.max(1, img.width)));
    scratch.width = sw; scratch.height = sh;
    const sg = scratch.getContext("2d", {willReadFrequently: true});
    sg.drawImage(img, 0, 0, sw, sh);
    const px = sg.getImageData(0, 0, sw, sh).data;
    const bins = [new Uint32Array(64), new Uint32Array(64), new Uint32Array(64)];
    let sum = 0;
    for (let i = 0; i < px.length; i += 4) {
      bins[0][px[i] >> 2]++; bins[1][px[i + 1] >> 2]++; bins[2][px[i + 2] >> 2]++;
      sum += px[i] + px[i + 1] + px[i + 2];
    }
    const [g, w, h] = sized($("histogram"));
    const peak = Math.max(1, ...bins.flatMap((b) => Array.from(b.slice(1, 63))));
    g.globalCompositeOperation = "lighter";
    ["#d04040", "#40b040", "#4060e0"].forEach((c, k) => {
      g.fillStyle = c;
      bins[k].forEach((n, i) => {
        const bh = Math.min(h, h * n / peak);
        g.fillRect(i * w / 64, h - bh, w / 64 + 0.5, bh);
      });
    });
    g.globalCompositeOperation = "source-over";
    return sum / (px.length / 4 * 3);
  }

  // ------------------------------------------------------------------ results
  function fileLinks(files) {
    const out = [];
    for (const [key, label] of [["tiff", "TIFF"], ["fits", "FITS"], ["preview", "JPEG"], ["sidecar", "sidecar"]]) {
      if (!files[key]) continue;
      const a = document.createElement("a");
      a.href = `/files/${encodeURIComponent(files[key])}`;
      a.textContent = label;
      a.dataset.file = key;
      a.download = files[key];
      out.push(a);
    }
    return out;
  }

  // Why a result is partial: how it stopped, or (stopped as planned) the frames the camera dropped.
  function why(r) {
    if (r.stop_reason !== "complete") return r.stop_reason;
    const d = (r.summary || {}).dropped || {};
    const n = (d.ring || 0) + (d.camera || 0);
    return n ? `${n} frame${n === 1 ? "" : "s"} dropped` : "fewer frames than asked";
  }

  function showResult(r) {
    view.result = r;
    $("result").hidden = false;
    $("noresult").hidden = true;
    const s = r.summary || {};
    $("result-title").textContent = `${r.name}: ${r.partial ? "partial (" + why(r) + ")" : "complete"}` +
      (s.frames_accepted !== undefined ? `, ${s.frames_accepted} of ${s.frames_seen} frames stacked` : "");
    $("result").dataset.name = r.name;
    if (r.files.preview) $("result-preview").src = `/files/${encodeURIComponent(r.files.preview)}?v=${Date.now()}`;
    $("result-links").replaceChildren(...fileLinks(r.files));
  }

  async function loadResults() {
    let j;
    try { j = await api("/api/results"); } catch (e) { message(e.message); return; }
    $("results").replaceChildren(...j.results.map((r) => {
      const li = document.createElement("li");
      li.dataset.name = r.name;
      const b = document.createElement("button");
      b.type = "button"; b.className = "linklike"; b.textContent = r.name;
      b.onclick = () => showResult({name: r.name, partial: !!r.partial, stop_reason: r.partial ? "partial" : "complete",
                                    files: r.files, summary: {}});
      li.appendChild(b);
      if (r.partial) { const t = document.createElement("span"); t.className = "tag"; t.textContent = "partial"; li.appendChild(t); }
      const when = document.createElement("div");
      when.className = "when";
      when.textContent = `${new Date(r.modified_unix_s * 1000).toLocaleString()} · ${(r.size_bytes / 1e6).toFixed(1)} MB `;
      when.append(...fileLinks(r.files));
      li.appendChild(when);
      return li;
    }));
  }

  // ------------------------------------------------------------------ controls
  $("expose-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const unit = $("length-unit").value, n = Number($("length").value);
    const body = {blur_fill: $("blur_fill").value};
    if (unit === "until_stopped") body.until_stopped = true;  // a live session: no length, Stop ends it
    else body[unit] = unit === "n_frames" ? Math.round(n) : n;
    // As typed (1/100, 10ms, 0.01): the server reads them as `sssi config set` does
    for (const k of ["exposure_s", "interval_s"]) if ($(k).value.trim() !== "") body[k] = $(k).value.trim();
    if ($("name").value.trim()) body.name = $("name").value.trim();
    try {
      const j = await api("/api/expose", body);
      message(`started ${j.result.name}`, "info");
    } catch (e) { message(e.message); }
  });

  // A live session needs no length.
  $("length-unit").addEventListener("change", () => {
    const live = $("length-unit").value === "until_stopped";
    $("length").disabled = live;
    $("length").required = !live;
  });

  $("stop").addEventListener("click", async () => {
    try {
      const j = await api("/api/stop", {});
      message(j.result.ending ? "stopping: what is stacked is the complete result" : "nothing to stop", "info");
    } catch (e) { message(e.message); }
  });

  $("abort").addEventListener("click", async () => {
    try {
      const j = await api("/api/abort", {});
      message(j.result.aborting ? `aborting ${j.result.name}: the frames so far are being saved` : "nothing to abort", "info");
    } catch (e) { message(e.message); }
  });

  let cameraSettings = {};
  // A setting's value as the panel shows it: seconds in words (value_text) when the server gave them.
  const shown = (s) => String(s.value_text ?? s.value ?? "");
  async function loadCamera() {
    let j;
    try { j = await api("/api/config"); } catch (e) { $("camera-fields").textContent = e.message; return; }
    cameraSettings = j.result.settings || {};
    const rows = Object.entries(cameraSettings).map(([name, s]) => {
      const label = document.createElement("label");
      label.textContent = name.replace(/_/g, " ").replace(/ s$/, ", s").replace(/ db$/, ", dB") + " ";
      let input;
      if (s.choices && s.choices.length) {
        input = document.createElement("select");
        // seconds in words (1/800), as the camera's screen says them; sent back as such
        for (const c of s.choices_text || s.choices) { const o = document.createElement("option"); o.value = o.textContent = c; input.appendChild(o); }
      } else {
        input = document.createElement("input");
        // seconds are text, read in words on the server (1/100, 10ms): a number field drops the letters
        const seconds = s.kind === "float" && /_s$/.test(name);
        input.type = !seconds && (s.kind === "float" || s.kind === "int") ? "number" : "text";
        if (seconds) input.placeholder = "1/100, 10ms, 0.01";
        if (input.type === "number") { input.step = s.kind === "int" ? "1" : "any"; if (s.min !== null && s.min !== undefined) input.min = s.min; if (s.max !== null && s.max !== undefined) input.max = s.max; }
      }
      input.value = shown(s);
      input.name = name;
      input.dataset.kind = s.kind || "";
      input.disabled = !!s.readonly;
      label.appendChild(input);
      return label;
    });
    $("camera-fields").replaceChildren(...rows);
  }
  $("camera").addEventListener("toggle", () => { if ($("camera").open) loadCamera(); });
  $("camera-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const values = {};
    for (const input of $("camera-fields").querySelectorAll("input, select")) {
      if (input.disabled) continue;
      if (cameraSettings[input.name] && shown(cameraSettings[input.name]) === input.value) continue;
      values[input.name] = input.type === "number" ? Number(input.value) : input.value;
    }
    if (!Object.keys(values).length) { message("no setting changed", "info"); return; }
    try {
      await api("/api/config", {values});
      message(`camera set: ${Object.entries(values).map(([k, v]) => k + "=" + v).join(", ")}`, "info");
      loadCamera();
    } catch (e) { message(e.message); }
  });

  window.addEventListener("resize", queueRender);
  connect();
  loadResults();
})();
