// EWR fleet view: draws /api/scenario once, then every state from /api/state and /api/events (SSE).
// Everything shown is text from the coordinator: set with textContent only, never parsed as HTML.
"use strict";
(function () {
  const SVG = "http://www.w3.org/2000/svg";
  const COLORS = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2",
                  "#7f7f7f", "#bcbd22"];
  const token = new URLSearchParams(location.search).get("token");
  const q = token ? "?token=" + encodeURIComponent(token) : "";
  let layout = null, unit = 10;
  const $ = (id) => document.getElementById(id);
  const color = (k) => COLORS[k % COLORS.length];
  const X = (ne) => ne[1], Y = (ne) => -ne[0];           // east right, north up

  function el(tag, attrs, parent, ns) {
    const e = ns === false ? document.createElement(tag) : document.createElementNS(SVG, tag);
    for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function div(cls, text, parent) {
    const e = document.createElement("div");
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    if (parent) parent.appendChild(e);
    return e;
  }
  const fmt = (x, d) => (x === null || x === undefined) ? "-" : Number(x).toFixed(d === undefined ? 1 : d);

  function drawStatic(lay) {
    layout = lay;
    const pts = lay.nodes.slice();
    if (!pts.length) pts.push([-1000, -1000], [1000, 1000]);
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const p of pts) { x0 = Math.min(x0, X(p)); x1 = Math.max(x1, X(p)); y0 = Math.min(y0, Y(p)); y1 = Math.max(y1, Y(p)); }
    const pad = 0.06 * Math.max(x1 - x0, y1 - y0, 100);
    $("map").setAttribute("viewBox", [x0 - pad, y0 - pad, x1 - x0 + 2 * pad, y1 - y0 + 2 * pad].join(" "));
    unit = Math.max(x1 - x0, y1 - y0, 100) / 100;
    const ge = $("edges"), gp = $("points");
    for (const [a, b] of lay.edges) {
      const p = lay.nodes[a], r = lay.nodes[b];
      el("line", {x1: X(p), y1: Y(p), x2: X(r), y2: Y(r), class: "edge", "stroke-width": unit * 0.12}, ge);
    }
    lay.nodes.forEach((p, i) => el("circle", {cx: X(p), cy: Y(p), r: unit * 0.35, class: "node", "data-node": i}, gp));
    for (const s of lay.truck_stops) {
      const p = lay.nodes[s];
      if (p) el("rect", {x: X(p) - unit, y: Y(p) - unit, width: 2 * unit, height: 2 * unit, fill: "#6b7280",
                         class: "stop", "data-node": s}, gp);
    }
    for (const c of lay.uav_customers) {
      const p = lay.nodes[c];
      if (!p) continue;
      el("circle", {cx: X(p), cy: Y(p), r: unit * 1.2, fill: "#fff", stroke: "#2563eb", "stroke-width": unit * 0.3,
                   class: "customer", id: "cust-" + c}, gp);
      const t = el("text", {x: X(p) + unit * 1.6, y: Y(p) + unit * 0.6, "font-size": unit * 2, fill: "#2563eb"}, gp);
      t.textContent = "c" + c;
    }
    if (lay.depot !== null && lay.nodes[lay.depot]) {
      const p = lay.nodes[lay.depot];
      el("rect", {x: X(p) - 1.6 * unit, y: Y(p) - 1.6 * unit, width: 3.2 * unit, height: 3.2 * unit, fill: "#111",
                  class: "depot"}, gp);
      const t = el("text", {x: X(p), y: Y(p) + 4.4 * unit, "font-size": unit * 2.2, "text-anchor": "middle"}, gp);
      t.textContent = "depot";
    }
    $("mission").textContent = "mission " + (lay.mission_id || "-");
  }

  function plot(svg, hist) {
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    const W = 600, H = 80;
    svg.setAttribute("viewBox", "0 0 " + W + " " + H);
    const pts = hist.filter((h) => h[1] !== null);
    if (pts.length < 2) { const t = el("text", {x: 6, y: 44, "font-size": 12, fill: "#888"}, svg); t.textContent = "E_rem vs certified need: waiting for data"; return; }
    const t0 = pts[0][0], t1 = pts[pts.length - 1][0];
    let lo = Infinity, hi = -Infinity;
    for (const h of pts) for (const v of [h[1], h[2]]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    lo = Math.min(lo, 0); hi = Math.max(hi, lo + 1) * 1.15;
    const sx = (t) => 44 + (W - 48) * (t - t0) / Math.max(t1 - t0, 1e-9), sy = (v) => H - 12 - (H - 18) * (v - lo) / (hi - lo);
    const line = (k, attrs) => {
      const d = pts.filter((h) => h[k] !== null).map((h) => sx(h[0]).toFixed(1) + "," + sy(h[k]).toFixed(1)).join(" ");
      el("polyline", Object.assign({points: d, fill: "none"}, attrs), svg);
    };
    el("line", {x1: 44, x2: W - 4, y1: sy(0), y2: sy(0), stroke: "#ccc", "stroke-width": 0.8}, svg);
    line(1, {stroke: "#1f2a37", "stroke-width": 1.6, class: "erem"});
    line(2, {stroke: "#d62728", "stroke-width": 1.2, "stroke-dasharray": "4 2", class: "need"});
    const lab = (x, y, s, c) => { const t = el("text", {x: x, y: y, "font-size": 11, fill: c || "#555"}, svg); t.textContent = s; };
    lab(2, sy(hi) + 8, fmt(hi, 0) + " Wh"); lab(2, H - 2, fmt(lo, 0));
    lab(W - 300, 11, "\u2014 E_rem", "#1f2a37"); lab(W - 240, 11, "- - certified need (E_rem - margin)", "#d62728");
    lab(W - 110, H - 2, "t " + fmt(t0, 0) + "-" + fmt(t1, 0) + " s");
  }

  function card(u) {
    let c = document.getElementById("card-" + u.id);
    if (!c) {
      c = div("card", undefined, $("cards"));
      c.id = "card-" + u.id;
      c.style.setProperty("--c", color(u.id));
      const h = document.createElement("h2"); c.appendChild(h);
      const name = document.createElement("span"); name.className = "uav-name"; name.textContent = u.label; h.appendChild(name);
      const ph = document.createElement("span"); ph.className = "phase"; h.appendChild(ph);
      const alive = document.createElement("span"); alive.className = "alive"; h.appendChild(alive);
      div("kv", undefined, c);
      div("event", undefined, c);
      el("svg", {class: "plot"}, c);
    }
    const ph = c.querySelector(".phase");
    ph.textContent = u.phase; ph.className = "phase " + u.phase;
    c.querySelector(".alive").textContent = u.alive ? "" : "(no liveliness)";
    const kv = c.querySelector(".kv");
    kv.textContent = "";
    const rows = [["E_rem", fmt(u.e_rem_wh) + " Wh"], ["margin", fmt(u.margin_wh) + " Wh"],
                  ["need", fmt(u.need_wh) + " Wh"], ["next", u.next_node === null ? "-" : String(u.next_node)],
                  ["assigned", u.assigned.map((x) => "c" + x).join(" ") || "-"],
                  ["delivered", u.delivered.map((x) => "c" + x).join(" ") || "-"],
                  ["alt", fmt(u.alt_rel_m, 0) + " m"], ["age", fmt(u.age_s) + " s"]];
    for (const [k, v] of rows) {
      const a = document.createElement("span"); a.textContent = k; kv.appendChild(a);
      const b = document.createElement("span"); b.textContent = v; kv.appendChild(b);
      if (k === "margin" && u.margin_wh !== null && u.margin_wh < 0) b.className = "neg";
      if (k === "margin") b.className += " margin";
    }
    const ev = c.querySelector(".event");
    if (u.last_event) {
      ev.className = "event";
      ev.textContent = "last " + u.last_event.kind + (u.last_event.t_s !== null ? " at t " + fmt(u.last_event.t_s, 0) + " s" : "") +
        (u.last_event.delivery_id ? " (" + u.last_event.delivery_id + ")" : "") + ": " + (u.last_event.reason || "(no reason recorded)");
    } else { ev.className = "event none"; ev.textContent = "no refusal or divert"; }
    plot(c.querySelector(".plot"), u.history || []);
  }

  function update(st) {
    if (!st || !st.uavs) return;
    if (st.deliveries) {
      $("delivered-count").textContent = String(st.deliveries.delivered);
      $("delivery-total").textContent = String(st.deliveries.total);
    }
    const t = st.truck || {};
    $("truck-status").textContent = "truck " + (t.status || "-") + (t.t_s !== undefined ? " at t " + fmt(t.t_s, 0) + " s" : "") +
      (st.coordinator === "down" ? " (coordinator down)" : "");
    const gr = $("route"); gr.textContent = "";
    if (t.route) el("polyline", {points: t.route.map((p) => X(p) + "," + Y(p)).join(" "), fill: "none", stroke: "#444",
                                 "stroke-width": unit * 0.35, "stroke-dasharray": (unit * 1.5) + " " + unit, class: "truck-route"}, gr);
    const gt = $("truck"); gt.textContent = "";
    if (t.ne_m) {
      el("rect", {x: X(t.ne_m) - 1.3 * unit, y: Y(t.ne_m) - 0.9 * unit, width: 2.6 * unit, height: 1.8 * unit,
                  fill: "#f59e0b", stroke: "#7c4a03", "stroke-width": unit * 0.2, id: "truck-marker"}, gt);
    }
    if (layout) {
      for (const c of layout.uav_customers) {
        const e = document.getElementById("cust-" + c);
        if (e) { e.setAttribute("stroke", "#2563eb"); e.setAttribute("stroke-width", unit * 0.3); e.setAttribute("fill", "#fff"); }
      }
    }
    const gk = $("tracks"), gu = $("uavs");
    gk.textContent = ""; gu.textContent = "";
    const placed = [];                                      // label positions: UAVs close together stack
    for (const u of st.uavs) {
      const col = color(u.id);
      for (const cst of u.assigned) {
        const e = document.getElementById("cust-" + cst);
        if (e) { e.setAttribute("stroke", col); e.setAttribute("stroke-width", unit * 0.6);
                 if (u.delivered.indexOf(cst) >= 0) e.setAttribute("fill", col); }
      }
      if (u.track && u.track.length > 1)
        el("polyline", {points: u.track.map((p) => X(p) + "," + Y(p)).join(" "), fill: "none", stroke: col,
                        "stroke-width": unit * 0.4, "stroke-opacity": 0.8, class: "track"}, gk);
      if (u.plan && u.plan.path && u.plan.path.length > 1 && layout && layout.nodes.length)
        el("polyline", {points: u.plan.path.filter((n) => layout.nodes[n]).map((n) => X(layout.nodes[n]) + "," + Y(layout.nodes[n])).join(" "),
                        fill: "none", stroke: col, "stroke-width": unit * 0.25, "stroke-dasharray": unit + " " + unit, class: "plan"}, gk);
      if (u.ne_m) {
        const g = el("g", {class: "uav", "data-uav": u.id}, gu);
        el("circle", {cx: X(u.ne_m), cy: Y(u.ne_m), r: unit * 1.1, fill: col, stroke: "#fff", "stroke-width": unit * 0.3}, g);
        let ly = Y(u.ne_m) - unit * 1.2;
        while (placed.some((p) => Math.abs(p[0] - X(u.ne_m)) < 9 * unit && Math.abs(p[1] - ly) < 2.6 * unit)) ly += 2.8 * unit;
        placed.push([X(u.ne_m), ly]);
        const tx = el("text", {x: X(u.ne_m) + unit * 1.6, y: ly, "font-size": unit * 2.4,
                               "font-weight": "bold", fill: col, class: "uav-label"}, g);
        tx.textContent = u.label;
      }
      card(u);
    }
  }

  function connect() {
    if (!window.EventSource) return;
    const es = new EventSource("api/events" + q);
    es.addEventListener("state", (ev) => { $("link").textContent = "live"; $("link").className = "link up"; update(JSON.parse(ev.data)); });
    es.onerror = () => { $("link").textContent = "disconnected (retrying)"; $("link").className = "link down"; };
  }

  fetch("api/scenario" + q).then((r) => r.json()).then(drawStatic)
    .then(() => fetch("api/state" + q)).then((r) => r.json()).then((st) => {
      update(st);
      $("link").textContent = "snapshot"; 
      connect();
    }).catch((e) => { $("link").textContent = "error: " + e; });
})();
