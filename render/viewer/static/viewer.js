// jaxcaustics viewer page: draws the frames the server streams over /ws, sends clicks and
// settings. Protocol: see render/viewer/__init__.py. No build step, no dependencies.
"use strict";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
const ctx = canvas.getContext("2d");
// State the browser test reads: frames drawn, the last frame's sequence number, drops made.
const viewer = (window.viewer = { frames: 0, seq: -1, drops: [], errors: [], hello: null });

let ws = null;
let pendingMeta = null;
let arrivals = [];
let fitLosses = [];

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

function status(text, error = false) {
  $("status").textContent = text;
  $("status").className = error ? "error" : "";
}

function connect() {
  ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "blob";
  ws.onmessage = (ev) => (typeof ev.data === "string" ? onJSON(JSON.parse(ev.data)) : onFrame(ev.data));
  ws.onclose = () => {
    status("disconnected — retrying…");
    setTimeout(connect, 1000);
  };
  ws.onopen = () => status("");
}

function applyState(s) {
  $("pause").checked = s.paused;
  $("below").checked = s.below;
  $("chromatic").checked = s.chromatic;
}

function onJSON(msg) {
  switch (msg.type) {
    case "hello":
      viewer.hello = msg;
      canvas.width = msg.width;
      canvas.height = msg.height;
      applyState(msg);
      break;
    case "frame":
      pendingMeta = msg;
      break;
    case "state":
      applyState(msg);
      break;
    case "drop":
      viewer.drops.push(msg);
      break;
    case "file":
      download(msg);
      status(`saved ${msg.name}`);
      break;
    case "record_started":
      status(`recording ${msg.frames} frames…`);
      break;
    case "record_progress":
      status(`recording ${msg.done}/${msg.total}`);
      break;
    case "fit_started":
      fitLosses = [];
      drawLoss();
      $("fit-current").removeAttribute("src"); // the new fit's caustics replace the last fit's
      $("fit-status").textContent = `fitting (${msg.mode})…`;
      break;
    case "fit_progress":
      if (msg.loss !== null) fitLosses.push(msg.loss);
      if (msg.image) $("fit-current").src = "data:image/png;base64," + msg.image;
      drawLoss();
      $("fit-status").textContent = `stage ${msg.stage}: loss ${fmt(msg.loss)} (${msg.seconds.toFixed(1)} s)`;
      break;
    case "fit_done":
      fitLosses = msg.history.length ? msg.history : fitLosses;
      drawLoss();
      $("fit-current").src = "data:image/png;base64," + msg.image;
      $("fit-target").src = "data:image/png;base64," + msg.target;
      $("fit-status").textContent = `done: loss ${fmt(msg.loss)}`;
      break;
    case "error":
      viewer.errors.push(msg.message);
      if (drag && drag.mode === "drops" && /misses the water/.test(msg.message)) {
        drag.mode = "orbit"; // a drag that starts off the water turns the camera
      } else if (!/misses the water/.test(msg.message)) {
        status(msg.message, true);
      }
      break;
  }
}

function fmt(x) {
  return x === null || x === undefined ? "–" : Number(x).toExponential(3);
}

async function onFrame(blob) {
  const meta = pendingMeta;
  pendingMeta = null;
  try {
    const bitmap = await createImageBitmap(blob);
    ctx.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
    bitmap.close();
  } finally {
    if (meta) {
      send({ type: "ack", seq: meta.seq }); // only now may the next frame come
      viewer.seq = meta.seq;
    }
    viewer.frames += 1;
  }
  const now = performance.now();
  arrivals.push(now);
  while (arrivals.length && now - arrivals[0] > 1000) arrivals.shift();
  if (meta) showStats(meta);
}

function showStats(meta) {
  const passes = Object.entries(meta.timings).map(([k, v]) => `${k.padEnd(9)}${v.toFixed(1).padStart(6)} ms`);
  $("stats").textContent = [
    `${arrivals.length} fps  (render ${meta.render_fps.toFixed(0)}/s, sim ${meta.sim_rate.toFixed(0)} steps/s)`,
    `frame age ${meta.age_ms.toFixed(0)} ms  step ${meta.step}  pages ${meta.clients}`,
    ...passes,
  ].join("\n");
}

function download(msg) {
  const bytes = Uint8Array.from(atob(msg.data), (c) => c.charCodeAt(0));
  const url = URL.createObjectURL(new Blob([bytes], { type: msg.mime }));
  const a = document.createElement("a");
  a.href = url;
  a.download = msg.name;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

// -- pointer: drops on the water, orbit elsewhere or with Shift ---------------------------
let drag = null;

function framePixel(ev) {
  const r = canvas.getBoundingClientRect();
  return [((ev.clientX - r.left) * canvas.width) / r.width, ((ev.clientY - r.top) * canvas.height) / r.height];
}

function dropAt(x, y, scale) {
  send({
    type: "click", x_px: x, y_px: y,
    radius: Number($("radius").value), strength: Number($("strength").value) * scale,
  });
}

canvas.addEventListener("pointerdown", (ev) => {
  const [x, y] = framePixel(ev);
  canvas.setPointerCapture(ev.pointerId);
  drag = { mode: ev.shiftKey || ev.button !== 0 ? "orbit" : "drops", x, y, t: performance.now() };
  if (drag.mode === "drops") dropAt(x, y, 1.0);
});

canvas.addEventListener("pointermove", (ev) => {
  if (!drag) return;
  const [x, y] = framePixel(ev);
  const now = performance.now();
  if (now - drag.t < 50) return; // at most ~20 messages a second while dragging
  if (drag.mode === "orbit") {
    send({ type: "orbit", dyaw: (x - drag.x) * 0.01, dpitch: (y - drag.y) * 0.01 });
  } else if (Math.hypot(x - drag.x, y - drag.y) > 3 && x >= 0 && y >= 0 && x < canvas.width && y < canvas.height) {
    dropAt(x, y, 0.4);
  } else return;
  Object.assign(drag, { x, y, t: now });
});

const endDrag = () => (drag = null);
canvas.addEventListener("pointerup", endDrag);
canvas.addEventListener("pointercancel", endDrag);
canvas.addEventListener("contextmenu", (ev) => ev.preventDefault());

// -- controls -------------------------------------------------------------------------------
for (const id of ["radius", "strength"]) {
  $(id).addEventListener("input", () => ($(`${id}-out`).textContent = $(id).value));
}
$("below").addEventListener("change", () => send({ type: "view", below: $("below").checked }));
$("chromatic").addEventListener("change", () => send({ type: "chromatic", on: $("chromatic").checked }));
$("pause").addEventListener("change", () => send({ type: "pause", on: $("pause").checked }));
$("step").addEventListener("click", () => send({ type: "step", n: 1 }));
$("reset").addEventListener("click", () => send({ type: "reset" }));
$("save-png").addEventListener("click", () => send({ type: "save", format: "png" }));
$("save-exr").addEventListener("click", () => send({ type: "save", format: "exr" }));
$("record").addEventListener("click", () => send({ type: "record", frames: Number($("record-frames").value) }));

function sendSun() {
  const az = (Number($("sun-az").value) * Math.PI) / 180;
  const el = (Number($("sun-el").value) * Math.PI) / 180;
  // Direction the light travels: down, tilted away from the azimuth.
  send({ type: "sun", dir: [-Math.cos(el) * Math.cos(az), -Math.sin(el), -Math.cos(el) * Math.sin(az)] });
}
$("sun-az").addEventListener("change", sendSun);
$("sun-el").addEventListener("change", sendSun);

// -- fit panel ------------------------------------------------------------------------------
let fitImage = null;

function takeFile(file) {
  if (!file || !file.type.startsWith("image/")) return status("drop an image file", true);
  const reader = new FileReader();
  reader.onload = () => {
    fitImage = reader.result; // a data URL; the server accepts it as is
    $("fit-target").src = fitImage;
    $("fit-start").disabled = false;
  };
  reader.readAsDataURL(file);
}

const zone = $("drop-zone");
zone.addEventListener("dragover", (ev) => { ev.preventDefault(); zone.classList.add("over"); });
zone.addEventListener("dragleave", () => zone.classList.remove("over"));
zone.addEventListener("drop", (ev) => {
  ev.preventDefault();
  zone.classList.remove("over");
  takeFile(ev.dataTransfer.files[0]);
});
$("fit-file").addEventListener("change", (ev) => takeFile(ev.target.files[0]));
$("fit-start").addEventListener("click", () => {
  if (fitImage) send({ type: "fit", image: fitImage, mode: $("fit-mode").value, n_drops: Number($("fit-drops").value) });
});

function drawLoss() {
  const c = $("loss");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const ys = fitLosses.filter((v) => v > 0).map(Math.log10);
  if (ys.length < 1) return;
  const lo = Math.min(...ys), hi = Math.max(...ys), span = hi - lo || 1;
  g.strokeStyle = "#6cf";
  g.beginPath();
  ys.forEach((y, i) => {
    const px = ys.length === 1 ? c.width / 2 : (i * (c.width - 8)) / (ys.length - 1) + 4;
    const py = c.height - 6 - ((y - lo) * (c.height - 12)) / span;
    i ? g.lineTo(px, py) : g.moveTo(px, py);
  });
  g.stroke();
  g.fillStyle = "#9aa";
  g.fillText(`loss ${fmt(fitLosses[fitLosses.length - 1])} (log scale)`, 4, 12);
}

connect();
