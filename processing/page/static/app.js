// lightrig's operator page: the state arrives as server-sent events; the products' images arrive
// once per products directory as scene-linear float16 and are tonemapped here, so the exposure
// slider redraws at once without asking the server. No library, no network beyond this server.
"use strict";

const page = { state: null, images: null, stamp: null, ev: 0, loads: 0, events: 0, drawn: 0 };
window.lightrig = page; // read by the browser tests

const $ = (id) => document.getElementById(id);

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function fmt(x, digits = 3) {
  if (x === null || x === undefined || !Number.isFinite(Number(x))) return "-";
  const v = Number(x);
  return Math.abs(v) >= 1000 || (Math.abs(v) < 0.01 && v !== 0) ? v.toExponential(2) : v.toPrecision(digits);
}

function duration(s) {
  if (!Number.isFinite(s)) return "-";
  const d = Math.floor(s / 86400), h = Math.floor(s / 3600) % 24, m = Math.floor(s / 60) % 60;
  return (d ? d + " d " : "") + (d || h ? h + " h " : "") + m + " min " + Math.floor(s % 60) + " s";
}

function clock(t) {
  if (t === null || t === undefined) return "-";
  const d = typeof t === "number" ? new Date(t * 1000) : new Date(t);
  return Number.isNaN(d.getTime()) ? String(t) : d.toLocaleTimeString();
}

// ------------------------------------------------------------------ float16 images
let halfTable = null;
function halfToFloat(u16) {
  if (typeof Float16Array !== "undefined") return new Float32Array(new Float16Array(u16.buffer, u16.byteOffset, u16.length));
  if (!halfTable) {
    halfTable = new Float32Array(65536);
    for (let h = 0; h < 65536; h++) {
      const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 31, f = h & 1023;
      halfTable[h] = e === 0 ? s * f * 2 ** -24 : e === 31 ? (f ? NaN : s * Infinity) : s * (1 + f / 1024) * 2 ** (e - 15);
    }
  }
  const out = new Float32Array(u16.length);
  for (let i = 0; i < u16.length; i++) out[i] = halfTable[u16[i]];
  return out;
}

function parseBundle(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 7));
  if (magic !== "LRIMG1\n") throw new Error("not an image bundle");
  const n = new DataView(buf).getUint32(7, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 11, n)));
  const base = 11 + n, images = {};
  for (const im of header.images) {
    const bytes = buf.slice(base + im.offset, base + im.offset + im.bytes);
    const data = im.dtype === "f16" ? halfToFloat(new Uint16Array(bytes)) : new Uint8Array(bytes);
    images[im.name] = { w: im.width, h: im.height, c: im.channels, data };
  }
  return { header, images };
}

function srgb(x) {
  if (!(x > 0)) return 0;
  if (x >= 1) return 255;
  return Math.round(255 * (x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055));
}

function drawFloat(canvas, im, gain) {
  canvas.width = im.w; canvas.height = im.h;
  // willReadFrequently: the page's tests read the pixels back; the page itself never does
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  const out = ctx.createImageData(im.w, im.h), px = out.data, src = im.data;
  for (let i = 0, j = 0; i < src.length; i += 3, j += 4) {
    if (src[i] < 0) { px[j + 3] = 0; continue; } // outside a ball: transparent
    px[j] = srgb(src[i] * gain); px[j + 1] = srgb(src[i + 1] * gain); px[j + 2] = srgb(src[i + 2] * gain); px[j + 3] = 255;
  }
  if (canvas.id === "env") markMasks(px, im.w, im.h);
  ctx.putImageData(out, 0, 0);
}

function markMasks(px, w, h) {
  const m = page.images && page.images.masks;
  if (!m || m.w !== w || m.h !== h) return;
  const clipped = $("show-clipped").checked, filled = $("show-filled").checked;
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      const k = m.data[y * w + x], j = 4 * (y * w + x);
      if (filled && (k & 1)) { // unobserved: dimmed, with magenta diagonal hatching
        if ((x + y) % 8 < 2) { px[j] = 255; px[j + 1] = 0; px[j + 2] = 255; } else { px[j] >>= 1; px[j + 1] >>= 1; px[j + 2] >>= 1; }
      }
      if (clipped && (k & 2)) { px[j] = 255; px[j + 1] = 0; px[j + 2] = 0; }
    }
  }
}

function redraw() {
  if (!page.images) return;
  const gain = Math.pow(2, page.ev);
  for (const [name, im] of Object.entries(page.images)) {
    if (im.c !== 3) continue;
    let canvas = $(name);
    if (!canvas && name.startsWith("specular:")) canvas = levelCanvas(name);
    if (canvas) drawFloat(canvas, im, gain);
  }
  page.drawn++;
}

function levelCanvas(name) {
  const fig = el("figure"), c = el("canvas");
  c.id = name;
  fig.append(c, el("figcaption", "specular, roughness " + name.slice(9)));
  $("levels").append(fig);
  return c;
}

async function loadImages(products) {
  const stamp = products.id + "/" + products.stamp;
  if (page.stamp === stamp) return;
  const r = await fetch(products.files.images, { cache: "force-cache" });
  if (!r.ok) return; // replaced meanwhile: the next state names the new ones
  const { images } = parseBundle(await r.arrayBuffer());
  page.images = images;
  page.stamp = stamp;
  $("levels").replaceChildren();
  redraw();
}

// ------------------------------------------------------------------ the state
const STATE_WORDS = { idle: "watching", processing: "processing", stopped: "stopped", starting: "starting",
  disk_full: "output blocked: disk full", output_error: "output blocked", finished: "finished products" };

function renderDaemon(st) {
  const d = st.daemon;
  const badge = $("state");
  let word = "finished", cls = "finished";
  if (d) {
    cls = d.running === false && d.state !== "stopped" ? "not_running" : d.state || "?";
    word = cls === "not_running" ? "not running" : STATE_WORDS[d.state] || d.state;
    if (d.state === "processing" && d.in_hand) word = "processing " + d.in_hand;
  }
  badge.textContent = word;
  badge.className = "badge " + cls;
  $("title").textContent = st.title || "";
  const facts = $("facts");
  facts.replaceChildren();
  const add = (k, v) => { facts.append(el("dt", k), el("dd", v)); };
  if (d) {
    add("uptime", d.uptime_s !== null ? duration(d.uptime_s) : "-");
    const c = d.counts || {};
    add("takes", `${c.products || 0} done, ${c.unchanged || 0} unchanged, ${c.quarantined || 0} quarantined`);
    add("queue", d.queue_length ?? 0);
    if (d.watch) add("watching", d.watch);
    if (d.state_note) add("note", d.state_note);
    const lu = d.last_update;
    if (lu && typeof lu === "object") add("last update", `${lu.take} (${lu.outcome}) in ${fmt(lu.arrival_to_publish_ms, 4)} ms from arrival`);
  } else {
    add("products", st.title || "");
  }
  const body = $("stages").tBodies[0];
  body.replaceChildren();
  const stages = (d && d.last_update && d.last_update.stages_ms) || (st.products && st.products.timings_ms) || {};
  for (const [k, v] of Object.entries(stages)) {
    const tr = el("tr");
    tr.append(el("td", k), el("td", fmt(v, 4) + " ms"));
    body.append(tr);
  }
  const err = $("last-error");
  err.hidden = !(st.error || (d && d.last_error));
  if (st.error) { // OUT unreadable, or the state could not be built: said, not shown as "finished"
    err.textContent = String(st.error);
    badge.textContent = "error"; badge.className = "badge output_error";
  } else if (d && d.last_error) err.textContent = `${clock(d.last_error.time)} ${d.last_error.take || ""}: ${d.last_error.message}`;
}

function renderProducts(p) {
  $("no-products").hidden = !!p;
  $("products-take").textContent = p ? `${p.take} ${p.processed_at ? "(" + clock(p.processed_at) + ")" : ""}` : "";
  const warn = [];
  if (p) {
    if (p.clipped_pixels) warn.push(`${p.clipped_pixels} clipped pixels (saturated in every exposure: their radiance is a lower bound; red on the map)`);
    if (p.unobserved_fraction > 0.001) warn.push(`${(100 * p.unobserved_fraction).toFixed(1)}% of the sphere unobserved (filled in; hatched on the map)`);
    for (const w of p.warnings) warn.push(w);
  }
  $("warnings").textContent = warn.join(" \u2022 ");
  const tbody = $("lights").tBodies[0];
  tbody.replaceChildren();
  const svg = $("marks");
  svg.replaceChildren();
  for (const L of (p && p.lights) || []) {
    const tr = el("tr"), sw = el("span", null, "swatch");
    sw.style.background = L.colour_hex;
    const col = el("td"); col.append(sw);
    tr.append(el("td", L.index), el("td", fmt(L.azimuth_deg, 4) + "\u00b0"), el("td", fmt(L.elevation_deg, 3) + "\u00b0"),
      el("td", fmt(L.angular_radius_deg, 3) + "\u00b0"), el("td", fmt(L.irradiance_luminance, 4)),
      el("td", L.irradiance.map((v) => fmt(v, 3)).join(", ")), col);
    tbody.append(tr);
    if ($("show-lights").checked) markLight(svg, L);
  }
  if (p) {
    const pv = $("preview"), src = p.files.preview;
    if (pv.getAttribute("src") !== src) pv.src = src;
    loadImages(p).catch((e) => console.warn("images:", e.message));
  }
}

function markLight(svg, L) {
  // u = 0.5 + atan2(x, -z) / 2pi, v = acos(y) / pi, as in the products' convention
  const [x, y, z] = L.direction;
  const u = 0.5 + Math.atan2(x, -z) / (2 * Math.PI), v = Math.acos(Math.max(-1, Math.min(1, y))) / Math.PI;
  const r = Math.max(L.angular_radius_deg || 1, 1.5) / 180 * 0.5 * 1.8;
  const ns = "http://www.w3.org/2000/svg";
  const c = document.createElementNS(ns, "ellipse");
  c.setAttribute("cx", u); c.setAttribute("cy", v * 0.5);
  c.setAttribute("rx", r / Math.max(Math.sin(v * Math.PI), 0.15)); c.setAttribute("ry", r);
  c.setAttribute("fill", "none"); c.setAttribute("stroke", "#00e5ff"); c.setAttribute("stroke-width", "0.003");
  const t = document.createElementNS(ns, "text");
  t.setAttribute("x", u + 0.012); t.setAttribute("y", v * 0.5 - r - 0.004);
  t.setAttribute("font-size", "0.025"); t.setAttribute("fill", "#00e5ff");
  t.textContent = String(L.index);
  svg.append(c, t);
}

function renderHistory(st) {
  const tbody = $("history").tBodies[0];
  tbody.replaceChildren();
  for (const h of st.history || []) {
    const tr = el("tr", null, h.outcome);
    let change = "-";
    if (h.outcome === "quarantined") change = h.kind || "";
    else if (h.change) change = (h.change.changed === false ? "unchanged: " : "changed: ") + (h.change.reason || "");
    const skipped = Object.entries(h.skipped || {}).map(([k, v]) => `${k} (${v})`).join("; ");
    tr.append(el("td", clock(h.time)), el("td", h.take), el("td", h.outcome),
      el("td", h.latency_ms !== undefined ? fmt(h.latency_ms, 4) + " ms" : "-"), el("td", change), el("td", skipped || "-"));
    tbody.append(tr);
  }
  const qbody = $("quarantine").tBodies[0];
  qbody.replaceChildren();
  for (const q of st.quarantine || []) {
    const tr = el("tr");
    tr.dataset.take = q.take;
    tr.append(el("td", q.time ? clock(q.time) : "-"), el("td", q.take), el("td", q.kind || "-"), el("td", q.reason));
    qbody.append(tr);
  }
}

function render(st) {
  page.state = st;
  document.body.dataset.version = st.version;
  renderDaemon(st);
  renderProducts(st.products);
  renderHistory(st);
}

function connect() {
  const es = new EventSource("/api/events");
  es.addEventListener("state", (e) => {
    page.events++;
    $("link").textContent = "\u25cf live"; $("link").className = "link on";
    render(JSON.parse(e.data));
  });
  es.onerror = () => { $("link").textContent = "\u25cf reconnecting"; $("link").className = "link off"; };
}

function init() {
  page.loads++;
  const ev = $("ev");
  ev.addEventListener("input", () => {
    page.ev = Number(ev.value);
    $("ev-value").textContent = (page.ev >= 0 ? "+" : "") + page.ev.toFixed(1) + " EV";
    redraw();
  });
  $("ev-reset").addEventListener("click", () => { ev.value = "0"; ev.dispatchEvent(new Event("input")); });
  for (const id of ["show-clipped", "show-filled"]) $(id).addEventListener("change", redraw);
  $("show-lights").addEventListener("change", () => page.state && renderProducts(page.state.products));
  connect();
}

document.addEventListener("DOMContentLoaded", init);
