// HOPHY operator view.  Plain JavaScript, nothing loaded from elsewhere.
// Everything shown from the store or the bus goes in through textContent (never as HTML)
// or is drawn on the canvas, so names, SQL results and messages cannot inject markup.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");

  const state = {
    info: null,
    seq: 0,
    view: { scale: 1, ox: 0, oy: 0 },
    images: {},          // name -> HTMLImageElement (loaded)
    highlights: [],      // {seq, img, until}
    start: null, goal: null,
    routes: [],          // {label, colour, cells: [[r, c], ...]}
    area: [],            // [[x, y], ...] cell coordinates
    agents: {},          // name -> {status, progress, route}
    mission: null,
    seen: new Set(),     // change-set seqs already listed (a reconnect replays them)
    drag: null,
  };
  const ROUTE_COLOURS = { hophy: "#ff1493", astar: "#111111", clear: "#ff8c00", prm: "#7b2ff7",
                          rrtstar: "#00b7c7", rrtconnect: "#8b4513" };
  const AGENT_COLOURS = ["#1565c0", "#ef6c00", "#6a1b9a", "#00838f", "#c62828", "#558b2f"];
  window.hophy = { state: state };  // read by tests and by curious operators

  // -- helpers ------------------------------------------------------------------------------
  function el(tag, text, cls) {
    const e = document.createElement(tag);
    if (text !== undefined && text !== null) e.textContent = String(text);
    if (cls) e.className = cls;
    return e;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
  function fmt(v, digits) {
    if (v === null || v === undefined) return "–";
    if (typeof v === "number") return Number.isFinite(v) ? v.toFixed(digits) : String(v);
    return String(v);
  }
  function say(id, text, kind) {
    const m = $(id);
    m.textContent = text;
    m.className = "msg" + (kind ? " " + kind : "");
  }
  async function api(path, opts) {
    const o = Object.assign({ credentials: "same-origin" }, opts || {});
    if (o.body !== undefined && typeof o.body !== "string") {
      o.body = JSON.stringify(o.body);
      o.headers = Object.assign({ "Content-Type": "application/json" }, o.headers || {});
    }
    const r = await fetch(path, o);
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    if (!r.ok) {
      if (r.status === 401) $("login").hidden = false;
      const msg = data && data.message ? data.message : ("HTTP " + r.status);
      const err = new Error(msg);
      err.status = r.status;
      err.kind = data && data.error;
      throw err;
    }
    return data;
  }
  function loadImage(url) {
    return new Promise((resolve, reject) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => reject(new Error("could not load " + url));
      img.src = url;
    });
  }

  // -- coordinates --------------------------------------------------------------------------
  // cell coordinates: x = column, y = row, cell corners at integers
  function toScreen(x, y) { return [x * state.view.scale + state.view.ox, y * state.view.scale + state.view.oy]; }
  function toCell(px, py) { return [(px - state.view.ox) / state.view.scale, (py - state.view.oy) / state.view.scale]; }
  function canvasXY(ev) {
    const r = canvas.getBoundingClientRect();
    return [ev.clientX - r.left, ev.clientY - r.top];
  }
  function lonlat(x, y) {  // bilinear in the server's lattice (exact at its nodes)
    const L = state.info.lonlat_lattice, n = L.n;
    const u = Math.min(Math.max(x / state.info.width * n, 0), n - 1e-9);
    const v = Math.min(Math.max(y / state.info.height * n, 0), n - 1e-9);
    const i = Math.floor(u), j = Math.floor(v), fu = u - i, fv = v - j;
    const at = (a, jj, ii) => a[jj * (n + 1) + ii];
    const bil = (a) => (1 - fv) * ((1 - fu) * at(a, j, i) + fu * at(a, j, i + 1))
                     + fv * ((1 - fu) * at(a, j + 1, i) + fu * at(a, j + 1, i + 1));
    return [bil(L.lon), bil(L.lat)];
  }
  // where a cell centre is on the page (tests click there through real mouse events)
  window.hophy.cellToClient = function (col, row) {
    const [px, py] = toScreen(col + 0.5, row + 0.5);
    const r = canvas.getBoundingClientRect();
    return [r.left + px, r.top + py, px, py, r.width, r.height];
  };

  // -- drawing ------------------------------------------------------------------------------
  let pending = false;
  function redraw() {
    if (!pending) { pending = true; requestAnimationFrame(draw); }
  }
  function resize() {
    const r = canvas.getBoundingClientRect();
    const w = Math.max(100, Math.round(r.width)), h = Math.max(100, Math.round(r.height));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }
  function fit() {
    if (!state.info) return;
    resize();
    const s = Math.min(canvas.width / state.info.width, canvas.height / state.info.height) * 0.98;
    state.view.scale = s;
    state.view.ox = (canvas.width - state.info.width * s) / 2;
    state.view.oy = (canvas.height - state.info.height * s) / 2;
    redraw();
  }
  function drawImageCells(img) {
    // every image covers the map from its north-west corner, a whole number of pixels per
    // displayed cell; displayed cells are stride x stride map cells
    const s = state.info.stride;
    const shownW = Math.ceil(state.info.width / s);
    const cellsPerPx = s * shownW / img.naturalWidth;
    const [x0, y0] = toScreen(0, 0);
    // shrunk images (thin lines) are averaged, enlarged ones keep sharp cells
    ctx.imageSmoothingEnabled = cellsPerPx * state.view.scale < 1;
    ctx.imageSmoothingQuality = "high";
    ctx.drawImage(img, x0, y0, img.naturalWidth * cellsPerPx * state.view.scale,
                  img.naturalHeight * cellsPerPx * state.view.scale);
    ctx.imageSmoothingEnabled = false;
  }
  function drawPath(cells, colour, width) {
    if (!cells || cells.length === 0) return;
    ctx.beginPath();
    for (let i = 0; i < cells.length; i++) {
      const [px, py] = toScreen(cells[i][1] + 0.5, cells[i][0] + 0.5);
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    }
    ctx.strokeStyle = "rgba(255,255,255,0.85)";
    ctx.lineWidth = width + 2.5;
    ctx.lineJoin = "round";
    ctx.stroke();
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.stroke();
  }
  function marker(col, row, colour, label, square) {
    const [px, py] = toScreen(col + 0.5, row + 0.5);
    ctx.fillStyle = colour;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2;
    ctx.beginPath();
    if (square) ctx.rect(px - 6, py - 6, 12, 12); else ctx.arc(px, py, 6, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    if (label) {
      ctx.font = "12px system-ui, sans-serif";
      ctx.lineWidth = 3;
      ctx.strokeStyle = "rgba(255,255,255,0.9)";
      ctx.strokeText(label, px + 9, py - 7);
      ctx.fillStyle = "#111";
      ctx.fillText(label, px + 9, py - 7);
    }
  }
  function scaleBar() {
    const mPerPx = state.info.cell_size_m / state.view.scale;
    const target = 120 * mPerPx;
    const exp = Math.pow(10, Math.floor(Math.log10(target)));
    let len = exp;
    for (const m of [5, 2, 1]) { if (m * exp <= target) { len = m * exp; break; } }
    const px = len / mPerPx;
    const x = 14, y = canvas.height - 18;
    ctx.fillStyle = "rgba(255,255,255,0.85)";
    ctx.fillRect(x - 6, y - 20, px + 12, 30);
    ctx.fillStyle = "#000";
    ctx.fillRect(x, y, px / 2, 5);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 1;
    ctx.strokeRect(x + px / 2, y, px / 2, 5);
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(len >= 1000 ? (len / 1000) + " km" : len + " m", x, y - 6);
  }
  function draw() {
    pending = false;
    resize();
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!state.info) return;
    ctx.imageSmoothingEnabled = false;
    const base = state.images[$("base-layer").value];
    if (base) drawImageCells(base);
    if ($("show-gsnodes").checked && state.images.gsnodes) drawImageCells(state.images.gsnodes);
    if ($("show-coarse").checked && state.images.coarse) drawImageCells(state.images.coarse);
    if ($("show-blocked").checked && state.images.blocked) drawImageCells(state.images.blocked);
    const now = Date.now();
    state.highlights = state.highlights.filter((h) => h.until > now);
    for (const h of state.highlights) {
      ctx.globalAlpha = Math.min(1, (h.until - now) / 2000);
      drawImageCells(h.img);
      ctx.globalAlpha = 1;
    }
    if (state.highlights.length) setTimeout(redraw, 200);
    if (state.mission) {
      state.mission.paths_rc.forEach((p, i) => drawPath(p, AGENT_COLOURS[i % AGENT_COLOURS.length], 2.5));
      state.mission.tasks_rc.forEach((t, j) => marker(t[1], t[0], "#fdd835", "task " + j, true));
      state.mission.agents.forEach((a, i) => marker(a.depot_rc[1], a.depot_rc[0],
        AGENT_COLOURS[i % AGENT_COLOURS.length], a.name, false));
    }
    let ai = 0;
    for (const name of Object.keys(state.agents).sort()) {
      const a = state.agents[name];
      const colour = AGENT_COLOURS[ai++ % AGENT_COLOURS.length];
      if (a.route) drawPath(a.route, colour, 2);
      if (a.progress && a.progress.cell) marker(a.progress.cell[1], a.progress.cell[0], colour, name, false);
    }
    if (state.previous) {
      ctx.setLineDash([7, 5]);
      drawPath(state.previous.cells, "#555555", 2);
      ctx.setLineDash([]);
    }
    for (const r of state.routes) drawPath(r.cells, r.colour, 3);
    if (state.start) marker(state.start[0], state.start[1], "#ffffff", "start", false);
    if (state.goal) marker(state.goal[0], state.goal[1], "#333333", "goal", true);
    if (state.area.length) {
      ctx.beginPath();
      state.area.forEach((p, i) => {
        const [px, py] = toScreen(p[0], p[1]);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.closePath();
      ctx.fillStyle = "rgba(255,193,7,0.25)";
      ctx.fill();
      ctx.strokeStyle = "#ff6f00";
      ctx.lineWidth = 2;
      ctx.setLineDash([6, 4]);
      ctx.stroke();
      ctx.setLineDash([]);
    }
    scaleBar();
  }

  // -- images -------------------------------------------------------------------------------
  async function loadLayer(name, bust) {
    try {
      state.images[name] = await loadImage("/api/layer/" + name + (bust ? "?v=" + bust : ""));
      redraw();
    } catch (e) { say("action-msg", e.message, "error"); }
  }
  function loadAll() {
    const v = state.info.version;
    for (const n of ["landcover", "grade", "gsnodes", "coarse"]) loadLayer(n, v);
    loadLayer("blocked", v + "-" + state.seq);
  }

  // -- pointer --------------------------------------------------------------------------------
  canvas.addEventListener("mousedown", (ev) => {
    state.drag = { x: ev.clientX, y: ev.clientY, ox: state.view.ox, oy: state.view.oy, moved: false };
  });
  window.addEventListener("mousemove", (ev) => {
    if (state.info && ev.target === canvas) {
      const [px, py] = canvasXY(ev);
      const [x, y] = toCell(px, py);
      const inside = x >= 0 && y >= 0 && x < state.info.width && y < state.info.height;
      if (inside) {
        const [lon, lat] = lonlat(x, y);
        $("cursor").textContent = "lon " + lon.toFixed(5) + "  lat " + lat.toFixed(5) +
          "   cell " + Math.floor(x) + "," + Math.floor(y);
      } else {
        $("cursor").textContent = "";
      }
    }
    const d = state.drag;
    if (!d) return;
    const dx = ev.clientX - d.x, dy = ev.clientY - d.y;
    if (Math.abs(dx) + Math.abs(dy) > 4) d.moved = true;
    if (d.moved) { state.view.ox = d.ox + dx; state.view.oy = d.oy + dy; redraw(); }
  });
  window.addEventListener("mouseup", (ev) => {
    const d = state.drag;
    state.drag = null;
    if (!d || d.moved || ev.target !== canvas || !state.info) return;
    const [px, py] = canvasXY(ev);
    const [x, y] = toCell(px, py);
    if (x < 0 || y < 0 || x >= state.info.width || y >= state.info.height) return;
    if (tool() === "area") {
      state.area.push([Math.round(x * 10) / 10, Math.round(y * 10) / 10]);
      areaInfo();
    } else {
      const cell = [Math.floor(x), Math.floor(y)];
      if (!state.start || state.goal) {
        state.start = cell; state.goal = null; state.routes = []; state.previous = null;
        clear($("route-rows"));
      }
      else { state.goal = cell; queryRoute(); }
      $("start-pt").textContent = state.start ? state.start.join(",") : "click the map";
      $("goal-pt").textContent = state.goal ? state.goal.join(",") : "–";
    }
    redraw();
  });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const [px, py] = canvasXY(ev);
    const f = Math.exp(-ev.deltaY * 0.0015);
    const s = Math.min(Math.max(state.view.scale * f, 0.05), 80);
    const k = s / state.view.scale;
    state.view.ox = px - (px - state.view.ox) * k;
    state.view.oy = py - (py - state.view.oy) * k;
    state.view.scale = s;
    redraw();
  }, { passive: false });
  function tool() { return document.querySelector("input[name=tool]:checked").value; }
  function areaInfo() {
    $("area-info").textContent = state.area.length ? state.area.length + " corners" :
      'none drawn (tool "draw area", click the corners)';
    $("hint").textContent = tool() === "area" ? "click the corners of the area; then pick an action" :
      (state.start && !state.goal ? "click the goal" : "");
  }

  // -- routes ---------------------------------------------------------------------------------
  async function queryOne(method, minSeq) {
    const q = new URLSearchParams({ start: state.start.join(","), goal: state.goal.join(","),
                                    agent: $("agent").value, method: method });
    if (minSeq) q.set("min_seq", String(minSeq));
    return api("/api/route?" + q.toString());
  }
  function routeRow(d) {
    const tr = el("tr");
    tr.dataset.method = d.method;
    const sw = el("span", null, "swatch");
    sw.style.background = ROUTE_COLOURS[d.method] || "#444";
    const td = el("td");
    td.appendChild(sw);
    td.appendChild(document.createTextNode(d.method));
    tr.appendChild(td);
    tr.appendChild(el("td", d.status));
    const cost = el("td", fmt(d.cost, 3));
    cost.dataset.field = "cost";
    tr.appendChild(cost);
    tr.appendChild(el("td", d.feasible ? fmt(d.length_m, 0) + " m" : "–"));
    tr.appendChild(el("td", d.feasible ? fmt(d.time_s, 0) + " s" : "–"));
    tr.appendChild(el("td", d.feasible ? fmt(d.energy, 0) + " J" : "–"));
    tr.appendChild(el("td", fmt(d.query_ms, 1) + " ms"));
    return tr;
  }
  async function queryRoute(minSeq) {
    if (!state.start || !state.goal) return;
    const methods = ["hophy"];
    if ($("baseline").value) methods.push($("baseline").value);
    say("route-msg", "planning…");
    const rows = $("route-rows");
    const routes = [];
    const texts = [];
    clear(rows);
    for (const m of methods) {
      try {
        const d = await queryOne(m, minSeq);
        rows.appendChild(routeRow(d));
        if (d.feasible) routes.push({ label: m, colour: ROUTE_COLOURS[m] || "#444", cells: d.path_cells });
        texts.push(d.message ? m + ": " + d.message : "");
        if (m === "hophy") state.lastRoute = d;
      } catch (e) {
        texts.push(m + ": " + e.message);
      }
    }
    state.routes = routes;
    const err = texts.filter((t) => t).join("\n");
    const seq = state.lastRoute && state.lastRoute.seq !== undefined ? " at seq " + state.lastRoute.seq : "";
    say("route-msg", err || ("agent " + $("agent").value + seq), err ? "error" : "ok");
    $("route-msg").dataset.done = String(Date.now());
    redraw();
  }
  $("route-clear").addEventListener("click", () => {
    state.start = state.goal = null; state.routes = []; state.previous = null; clear($("route-rows"));
    $("start-pt").textContent = "click the map"; $("goal-pt").textContent = "–"; say("route-msg", ""); redraw();
  });
  $("baseline").addEventListener("change", () => queryRoute());
  $("agent").addEventListener("change", () => queryRoute());

  // -- operator actions ---------------------------------------------------------------------
  function summaryText(o) {
    let t = "seq " + o.seq + ": " + o.operator + " (" + o.kind + ") changed " + o.nodes + " GSNodes, " +
      o.edges + " edges, " + o.cells + " cells in " + fmt(o.elapsed_ms, 1) + " ms";
    if (o.agent_cells) for (const [a, n] of Object.entries(o.agent_cells)) {
      t += "\n  " + a + ": " + n.impassable + " cells impassable, " + n.passable + " passable";
    }
    return t;
  }
  async function act(body, needsArea) {
    if (needsArea && state.area.length < 3) { say("action-msg", "draw an area first: tool \"draw area\", click three or more corners", "error"); return; }
    say("action-msg", "sending…");
    try {
      const o = await api("/api/update", { method: "POST", body: body });
      say("action-msg", summaryText(o), "ok");
      $("action-msg").dataset.seq = String(o.seq);
      noteSeq(o.seq);
      if (needsArea) { state.area = []; areaInfo(); }
      if (state.start && state.goal) {
        state.previous = state.routes.find((r) => r.label === "hophy") || null;
        await queryRoute(o.seq);
      }
    } catch (e) {
      say("action-msg", "refused: " + e.message, "error");
    }
  }
  const area = () => state.area.map((p) => [p[0], p[1]]);
  $("act-block").addEventListener("click", () => act({ op: "block", area_cells: area() }, true));
  $("act-rain-area").addEventListener("click", () => act({ op: "rain", level: $("rain-level").value, area_cells: area() }, true));
  $("act-rain-map").addEventListener("click", () => act({ op: "rain", level: $("rain-level").value }, false));
  $("act-clear-area").addEventListener("click", () => act({ op: "clear", area_cells: area() }, true));
  $("act-clear-all").addEventListener("click", () => act({ op: "clear" }, false));
  $("area-clear").addEventListener("click", () => { state.area = []; areaInfo(); redraw(); });
  for (const r of document.querySelectorAll("input[name=tool]")) r.addEventListener("change", areaInfo);
  for (const id of ["base-layer", "show-gsnodes", "show-coarse", "show-blocked"]) $(id).addEventListener("change", redraw);
  $("fit").addEventListener("click", fit);
  window.addEventListener("resize", redraw);

  // -- change sets --------------------------------------------------------------------------
  function noteSeq(seq) {
    if (seq > state.seq) { state.seq = seq; $("seq").textContent = String(seq); }
  }
  function changeItem(c) {
    const li = el("li");
    li.value = c.seq;
    li.dataset.seq = String(c.seq);
    const s = c.summary || {};
    li.appendChild(el("strong", "seq " + c.seq));
    li.appendChild(document.createTextNode(" " + c.operator + " (" + c.kind + "): " + fmt(s.nodes, 0) +
      " GSNodes, " + fmt(s.cells, 0) + " cells"));
    return li;
  }
  async function onChange(c, live) {
    const list = $("changes");
    const old = list.querySelector('li[data-seq="' + c.seq + '"]');
    if (old) old.remove();
    const li = changeItem(c);
    if (live) li.className = "fresh";
    list.insertBefore(li, list.firstChild);
    noteSeq(c.seq);
    if (!live) return;
    if (c.version !== undefined && c.version !== state.info.version) {
      state.info.version = c.version;  // a relabel: the land cover changed
      loadAll();
    } else {
      loadLayer("blocked", state.info.version + "-" + c.seq);
    }
    try {
      const img = await loadImage("/api/change/" + c.seq + ".png");
      state.highlights.push({ seq: c.seq, img: img, until: Date.now() + 8000 });
      redraw();
    } catch (e) { /* an older change set's image may be gone */ }
    setTimeout(() => { li.className = ""; }, 8000);
  }

  // -- agents -------------------------------------------------------------------------------
  function renderAgents() {
    const ul = $("agents");
    clear(ul);
    const names = Object.keys(state.agents).sort();
    if (!names.length) { ul.appendChild(el("li", state.info && state.info.mode === "bus" ? "no agent process heard yet" : "live agents need --connect")); }
    for (const name of names) {
      const a = state.agents[name];
      const li = el("li");
      li.dataset.agent = name;
      li.appendChild(el("strong", name));
      const st = a.status || {};
      let t = "";
      if (a.status) t += " (" + (st.vehicle || "?") + ") seq " + st.seq + ", " + st.queries + " queries";
      if (a.progress) {
        const p = a.progress;
        t += "; " + p.event + ", " + fmt(p.remaining_m, 0) + " m to go";
      }
      li.appendChild(document.createTextNode(t));
      ul.appendChild(li);
    }
    const sel = $("agent");
    const want = (state.info && state.info.mode === "bus" && names.length) ? names : (state.info ? state.info.agents : []);
    const cur = sel.value;
    const have = Array.from(sel.options).map((o) => o.value);
    if (want.join("\n") !== have.join("\n")) {
      clear(sel);
      for (const n of want) { const o = el("option", n); o.value = n; sel.appendChild(o); }
      if (want.includes(cur)) sel.value = cur;
    }
  }
  function agent(name) {
    if (!state.agents[name]) state.agents[name] = { status: null, progress: null, route: null };
    return state.agents[name];
  }

  // -- the live feed ------------------------------------------------------------------------
  let feed = null;
  let bannerTimer = null;
  function banner(text, kind) {
    const b = $("banner");
    b.textContent = text;
    b.className = "banner " + kind;
    b.hidden = false;
    b.dataset.kind = kind;
    if (bannerTimer) clearTimeout(bannerTimer);
    if (kind === "back") bannerTimer = setTimeout(() => { b.hidden = true; }, 8000);
  }
  function startFeed() {
    if (feed) feed.close();
    feed = new EventSource("/api/events");
    const fs = $("feed-state");
    feed.onopen = () => { fs.textContent = "feed: live"; fs.className = "pill ok"; };
    feed.onerror = () => {
      fs.textContent = "feed: reconnecting"; fs.className = "pill bad";
      api("/api/info").catch(() => {});  // a 401 shows the secret form
    };
    const on = (kind, fn) => feed.addEventListener(kind, (ev) => {
      let d;
      try { d = JSON.parse(ev.data); } catch (e) { return; }
      fn(d);
    });
    on("hello", (d) => {
      const reload = !state.info || d.version !== state.info.version;
      state.info = d;
      noteSeq(d.seq);
      if (reload) loadAll();
      renderAgents();
    });
    on("change", (d) => {
      const fresh = state.feedReady && !state.seen.has(d.seq);
      state.seen.add(d.seq);
      onChange(d, fresh);
    });
    on("status", (d) => { agent(d.agent).status = d; renderAgents(); });
    on("progress", (d) => {
      const a = agent(d.agent);
      a.progress = d;
      if (d.route) a.route = d.route;
      renderAgents();
      redraw();
    });
    on("snapshot", (d) => {
      noteSeq(d.seq);
      api("/api/info").then((i) => { state.info = i; loadAll(); });
    });
    on("bus", (d) => {
      if (d.connected) banner(d.message, "back"); else banner(d.message, "lost");
      $("banner").dataset.connected = String(d.connected);
    });
    on("mission", () => {});
    on("closing", (d) => { banner(d.message, "lost"); });
    // change sets replayed on connect are listed, not flashed; later ones are live
    setTimeout(() => { state.feedReady = true; }, 300);
  }

  // -- SQL ----------------------------------------------------------------------------------
  $("sql-run").addEventListener("click", async () => {
    const table = $("sql-table");
    clear(table);
    say("sql-msg", "running…");
    try {
      const o = await api("/api/sql", { method: "POST", body: { sql: $("sql").value } });
      const head = el("thead"), tr = el("tr");
      for (const c of o.columns) tr.appendChild(el("th", c));
      head.appendChild(tr);
      table.appendChild(head);
      const body = el("tbody");
      for (const row of o.rows) {
        const r = el("tr");
        for (const v of row) r.appendChild(el("td", v === null ? "NULL" : (typeof v === "object" ? JSON.stringify(v) : v)));
        body.appendChild(r);
      }
      table.appendChild(body);
      say("sql-msg", o.rows.length + " row" + (o.rows.length === 1 ? "" : "s") + " in " + fmt(o.ms, 1) + " ms", "ok");
    } catch (e) {
      say("sql-msg", "refused: " + e.message, "error");
    }
  });

  // -- missions -----------------------------------------------------------------------------
  function showMission(o) {
    state.mission = o;
    const rows = $("mission-rows");
    clear(rows);
    o.agents.forEach((a, i) => {
      const tr = el("tr");
      const td = el("td");
      const sw = el("span", null, "swatch");
      sw.style.background = AGENT_COLOURS[i % AGENT_COLOURS.length];
      td.appendChild(sw);
      td.appendChild(document.createTextNode(a.name));
      tr.appendChild(td);
      tr.appendChild(el("td", a.type));
      tr.appendChild(el("td", a.tasks.join(", ")));
      tr.appendChild(el("td", fmt(a.time_s, 0) + " s"));
      tr.appendChild(el("td", fmt(a.length_m, 0) + " m"));
      rows.appendChild(tr);
    });
    say("mission-msg", o.n_tasks + " tasks, makespan " + fmt(o.makespan_s, 1) + " s, energy " +
        fmt(o.total_energy, 0) + " J (planned at seq " + o.seq + " in " + fmt(o.total_s, 1) + " s)", "ok");
    $("mission-msg").dataset.makespan = String(o.makespan_s);
    redraw();
  }
  $("m-plan").addEventListener("click", async () => {
    say("mission-msg", "planning…");
    try {
      const o = await api("/api/mission", { method: "POST", body: {
        team: $("m-team").value, tasks: parseInt($("m-tasks").value, 10), seed: parseInt($("m-seed").value, 10) } });
      showMission(o);
    } catch (e) { say("mission-msg", "refused: " + e.message, "error"); }
  });

  $("m-drive").addEventListener("click", async () => {
    if (!state.mission) { say("mission-msg", "plan a mission first", "error"); return; }
    say("mission-msg", "sending the routes…");
    try {
      const o = await api("/api/mission/drive", { method: "POST", body: {} });
      const lines = o.sent.map((x) => x.agent + " → " + x.process + ": driving, " + fmt(x.remaining_m, 0) + " m")
        .concat(o.refused.map((x) => x.agent + ": " + x.message));
      say("mission-msg", lines.join("\n"), o.refused.length ? "error" : "ok");
      $("mission-msg").dataset.driven = String(o.sent.length);
    } catch (e) { say("mission-msg", "refused: " + e.message, "error"); }
  });

  // -- start ----------------------------------------------------------------------------------
  $("login-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    location.href = "/?token=" + encodeURIComponent($("login-token").value);
  });
  async function init() {
    try {
      state.info = await api("/api/info");
    } catch (e) {
      say("route-msg", e.message, "error");
      return;
    }
    $("map-name").textContent = state.info.map;
    document.title = "HOPHY: " + state.info.map;
    $("mode").textContent = state.info.mode === "bus" ? "following the service via " + state.info.bus : "read-only file";
    state.seq = state.info.seq;
    $("seq").textContent = String(state.info.seq);
    for (const m of state.info.methods) {
      if (m === "hophy") continue;
      const o = el("option", m); o.value = m; $("baseline").appendChild(o);
    }
    if (!state.info.writable) {
      for (const id of ["act-block", "act-rain-area", "act-rain-map", "act-clear-area", "act-clear-all"]) $(id).title = "needs hophy web --connect";
    }
    renderAgents();
    fit();
    loadAll();
    try {
      const c = await api("/api/changes");
      for (const x of c.changes) { state.seen.add(x.seq); onChange(x, false); }
    } catch (e) { /* the feed replays them too */ }
    try {
      const m = await api("/api/mission");
      if (m.mission) showMission(m.mission);
    } catch (e) { /* shown when one is planned */ }
    startFeed();
    areaInfo();
    document.body.dataset.ready = "1";
  }
  init();
})();
