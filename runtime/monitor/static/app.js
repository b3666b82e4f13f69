// trailflow monitor page: state arrives on a websocket; panel images are pulled one at a time.
"use strict";

const NODE_W = 130, NODE_H = 38, COL_W = 165, ROW_H = 52, PAD = 10;
const panels = {};          // name -> {card, img, layersBox, off: Set, shown, inflight, info}
let lastEventT = 0;

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

function svg(tag, attrs = {}) {
  const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

function fmt(v, digits = 1) {
  return v === undefined || v === null ? "–" : (typeof v === "number" ? v.toFixed(digits) : String(v));
}

// ---- graph: columns by longest path from the sources ----
function layout(ids, links) {
  const depth = Object.fromEntries(ids.map(id => [id, 0]));
  for (let pass = 0; pass < ids.length; pass++) {
    let moved = false;
    for (const l of links) {
      if (l.source in depth && l.target in depth && depth[l.target] < depth[l.source] + 1) {
        depth[l.target] = depth[l.source] + 1; moved = true;
      }
    }
    if (!moved) break;
  }
  const rows = {}, pos = {};
  for (const id of ids) {
    const d = depth[id], r = rows[d] = (rows[d] || 0) + 1;
    pos[id] = {x: PAD + d * COL_W, y: PAD + (r - 1) * ROW_H};
  }
  return pos;
}

function renderGraph(snap) {
  const g = document.getElementById("graph");
  const rows = Object.fromEntries(snap.operators.map(r => [r.id, r]));
  const ids = snap.operators.map(r => r.id);
  const links = snap.graph ? snap.graph.links : [];
  const pos = layout(ids, links);
  g.replaceChildren();
  const defs = svg("defs");
  const marker = svg("marker", {id: "arrow", viewBox: "0 0 10 10", refX: 10, refY: 5, markerWidth: 7,
                                markerHeight: 7, orient: "auto"});
  marker.appendChild(svg("path", {d: "M0,0 L10,5 L0,10 z", fill: "#8a8f98"}));
  defs.appendChild(marker);
  g.appendChild(defs);
  for (const l of links) {
    const a = pos[l.source], b = pos[l.target];
    if (!a || !b) continue;
    const x1 = a.x + NODE_W, y1 = a.y + NODE_H / 2, x2 = b.x, y2 = b.y + NODE_H / 2, mx = (x1 + x2) / 2;
    const p = svg("path", {class: "edge", d: `M${x1},${y1} C${mx},${y1} ${mx},${y2} ${x2},${y2}`,
                           "marker-end": "url(#arrow)"});
    const t = svg("title"); t.textContent = `${l.source} → ${l.target}.${l.port}\n${l.key}\n${l.schema}`;
    p.appendChild(t);
    g.appendChild(p);
  }
  let w = 0, h = 0;
  for (const id of ids) {
    const r = rows[id], p = pos[id];
    const node = svg("g", {class: `node ${r.health}`, "data-op": id, "data-health": r.health,
                           transform: `translate(${p.x},${p.y})`});
    node.appendChild(svg("rect", {width: NODE_W, height: NODE_H, fill: `var(--${r.health})`}));
    const name = svg("text", {x: 8, y: 17}); name.textContent = id;
    const machine = svg("text", {x: 8, y: 32, class: "machine"});
    machine.textContent = `${r.machine || "?"} · ${r.health}`;
    const tip = svg("title"); tip.textContent = `${id} (${r.uses || "?"}) on ${r.machine}: ${r.health}`;
    node.append(name, machine, tip);
    g.appendChild(node);
    w = Math.max(w, p.x + NODE_W + PAD); h = Math.max(h, p.y + NODE_H + PAD);
  }
  // natural size (the card scrolls): a wide pipeline keeps legible labels
  g.setAttribute("viewBox", `0 0 ${Math.max(w, 100)} ${Math.max(h, 60)}`);
  g.setAttribute("width", Math.max(w, 100));
  g.setAttribute("height", Math.max(h, 60));
}

// ---- operator table ----
function renderTable(snap) {
  const body = document.querySelector("#operators tbody");
  body.replaceChildren(...snap.operators.map(r => {
    const tr = el("tr", {"data-op": r.id, "data-health": r.health});
    const dot = el("td"); dot.appendChild(el("span", {class: `dot ${r.health}`, title: r.health}));
    tr.appendChild(dot);
    const cells = [r.id, r.machine, fmt(r.in_hz), fmt(r.out_hz), fmt(r.latency_p50_ms, 2), fmt(r.latency_p95_ms, 2),
                   fmt(r.queue, 0), fmt(r.drops, 0), fmt(r.decode_errors, 0), fmt(r.restarts, 0), fmt(r.cpu),
                   fmt(r.rss_mb, 0)];
    cells.forEach((c, i) => tr.appendChild(el("td", i === 0 ? {class: "name"} : {}, c)));
    return tr;
  }));
}

// ---- timeline ----
function renderTimeline(snap) {
  const list = document.getElementById("timeline");
  list.replaceChildren(...snap.timeline.slice().reverse().map(e => {
    const li = el("li", {"data-kind": e.kind});
    li.appendChild(el("time", {}, new Date(e.t * 1000).toLocaleTimeString()));
    li.appendChild(el("span", {class: `kind ${e.kind}`}, e.kind));
    li.appendChild(document.createTextNode(e.text));
    return li;
  }));
  // an event a view caused (a pose-graph update redraws the map) flashes that view's panel
  const fresh = snap.timeline.filter(e => e.t > lastEventT);
  if (lastEventT > 0) {
    for (const e of fresh) {
      const p = e.view && panels[e.view];
      if (p) { p.card.classList.remove("flash"); void p.card.offsetWidth; p.card.classList.add("flash"); }
    }
  }
  for (const e of fresh) lastEventT = Math.max(lastEventT, e.t);
}

// ---- image panels: pull the next picture only when the previous one arrived ----
function panelFor(info) {
  if (panels[info.name]) return panels[info.name];
  const card = el("div", {class: "card panel", id: `panel-${info.name}`});
  card.appendChild(el("h2", {}, info.title || info.name));
  const layersBox = el("div", {class: "layers"});
  const img = el("img", {alt: info.title || info.name, "data-version": "-1"});
  const empty = el("div", {class: "empty"}, "waiting for data…");
  img.hidden = true;
  card.append(layersBox, empty, img);
  document.getElementById("panels").appendChild(card);
  const p = panels[info.name] = {card, img, empty, layersBox, off: new Set(), inflight: false, info, shownKey: ""};
  img.onload = () => { p.inflight = false; img.hidden = false; empty.hidden = true; requestImage(p); };
  img.onerror = () => { p.inflight = false; setTimeout(() => requestImage(p), 500); };
  return p;
}

function renderLayers(p) {
  const names = p.info.layers;
  const have = [...p.layersBox.querySelectorAll("input")].map(i => i.value);
  if (have.join() === names.join()) return;
  p.layersBox.replaceChildren(...names.map(n => {
    const label = el("label");
    const box = el("input", {type: "checkbox", value: n, "data-layer": n});
    box.checked = !p.off.has(n);
    box.onchange = () => { box.checked ? p.off.delete(n) : p.off.add(n); requestImage(p); };
    label.append(box, document.createTextNode(" " + n));
    return label;
  }));
}

function requestImage(p) {
  if (p.inflight || p.info.version <= 0) return;
  const layers = p.info.layers.filter(n => !p.off.has(n)).join(",");
  const key = `${p.info.version}|${layers}`;
  if (key === p.shownKey) return;
  p.inflight = true;
  p.shownKey = key;
  p.img.dataset.version = String(p.info.version);
  const q = p.info.layers.length ? `layers=${encodeURIComponent(layers)}&` : "";
  p.img.src = `/panel/${p.info.name}?${q}v=${p.info.version}`;
}

function renderPanels(snap) {
  for (const info of snap.panels) {
    const p = panelFor(info);
    p.info = info;
    renderLayers(p);
    requestImage(p);
  }
}

// ---- websocket ----
function update(snap) {
  document.getElementById("namespace").textContent =
    `namespace ${snap.namespace || "(none yet)"}` + (snap.graph ? ` · ${snap.graph.dataflows.join(", ")}` : "");
  renderGraph(snap);
  renderTable(snap);
  renderTimeline(snap);
  renderPanels(snap);
  document.body.dataset.generation = String(snap.generation);
}

function connect() {
  const link = document.getElementById("link");
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => { link.className = "link up"; link.textContent = "live"; };
  ws.onmessage = e => update(JSON.parse(e.data));
  ws.onclose = () => { link.className = "link down"; link.textContent = "offline"; setTimeout(connect, 1000); };
}

connect();
