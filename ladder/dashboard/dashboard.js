// The ladder dashboard page: one WebSocket pushes the host's state; writes are POST requests
// that carry the token the ladder command printed. No framework, no build step.
"use strict";

const PLOT_SECONDS = 60;
const PLOT_COLOURS = ["#2457c5", "#d9480f", "#2b8a3e", "#862e9c", "#e67700", "#0b7285"];
const $ = (selector, root = document) => root.querySelector(selector);

const page = {
  hello: null,
  fields: new Map(),      // name -> declaration
  values: {},             // name -> latest value
  history: new Map(),     // numeric field name -> [[time, value], ...]
  plotGroups: [],         // [{unit, names, canvas}]
  toasts: new Map(),      // text|loop -> element
  writing: new Set(),     // fields with a write in flight: their checkboxes are left alone
  reconnectDelay: 500,
};

function token() { return sessionStorage.getItem("ladder-token") || ""; }

function showAccess() {
  const badge = $("#access");
  badge.textContent = token() ? "token set: writes enabled" : "read-only";
  badge.className = "badge " + (token() ? "writable" : "readonly");
}

function element(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) {
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child);
  return node;
}

function formatNumber(value, digits = 3) {
  if (typeof value !== "number") return String(value);
  if (Number.isInteger(value)) return String(value);
  return value.toFixed(digits);
}

function formatField(name, value) {
  const field = page.fields.get(name);
  if (field && field.type === "float" && typeof value === "number") return value.toFixed(3);
  return formatNumber(value);
}

function isPlotted(field) { return field.type === "float" || field.type === "int"; }

// --- building the page from the hello message ---

function buildLoops(hello) {
  const body = $("#loops tbody");
  body.replaceChildren();
  for (const loop of hello.loops) {
    const row = element("tr", { "data-loop": loop.name });
    row.append(element("td", { text: loop.name }));
    row.append(element("td", { class: "num", text: `${loop.interval_ms} ms` }));
    row.append(element("td", { "data-col": "state" }, element("span", { class: "badge" })));
    for (const column of ["rate", "ticks", "p50", "p99", "max"]) {
      row.append(element("td", { class: "num", "data-col": column }));
    }
    const histogram = element("canvas", { class: "histogram", width: "180", height: "28" });
    row.append(element("td", { "data-col": "histogram" }, histogram));
    for (const column of ["op99", "overruns", "skipped", "restarts", "errors", "stalls"]) {
      row.append(element("td", { class: "num", "data-col": column }));
    }
    body.append(row);
  }
}

function buildFields(hello) {
  const body = $("#fields tbody");
  body.replaceChildren();
  page.fields.clear();
  for (const field of hello.fields) {
    page.fields.set(field.name, field);
    const row = element("tr", { "data-field": field.name, title: field.description || "" });
    row.append(element("td", { class: `kind kind-${field.kind}`, text: field.kind }));
    row.append(element("td", { text: field.name }));
    row.append(element("td", { class: "value num" }));
    let unit = field.unit || "";
    if (field.minimum !== null || field.maximum !== null) {
      unit += ` [${field.minimum ?? "-∞"}, ${field.maximum ?? "∞"}]`;
    }
    row.append(element("td", { class: "kind", text: unit }));
    const cell = element("td");
    if (field.writable) cell.append(writeControl(field));
    row.append(cell);
    body.append(row);
  }
}

function writeControl(field) {
  if (field.type === "bool") {
    const box = element("input", { type: "checkbox", "data-write": field.name });
    box.addEventListener("change", () => writeField(field.name, box.checked));
    return element("label", { class: "write" }, box);
  }
  const form = element("form", { class: "write", "data-write": field.name, autocomplete: "off" });
  const input = element("input", { type: "text", name: "value", placeholder: field.type });
  form.append(input, element("button", { type: "submit", text: "set" }));
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    writeField(field.name, input.value);
  });
  return form;
}

function buildPlots(hello) {
  const groups = new Map();
  for (const field of hello.fields) {
    if (!isPlotted(field)) continue;
    const unit = field.unit || "(no unit)";
    if (!groups.has(unit)) groups.set(unit, []);
    groups.get(unit).push(field.name);
    if (!page.history.has(field.name)) page.history.set(field.name, []);
  }
  const container = $("#plots");
  container.replaceChildren();
  page.plotGroups = [];
  for (const [unit, names] of groups) {
    const canvas = element("canvas", { "data-unit": unit });
    const legend = element("div", { class: "legend" });
    names.forEach((name, index) => {
      const swatch = element("i");
      swatch.style.background = PLOT_COLOURS[index % PLOT_COLOURS.length];
      legend.append(element("span", {}, swatch, name));
    });
    container.append(element("div", { class: "plot" }, element("strong", { text: unit }), canvas, legend));
    page.plotGroups.push({ unit, names, canvas });
  }
  if (!page.plotGroups.length) container.append(element("p", { class: "empty", text: "no numeric fields" }));
}

// --- live updates ---

function showSample(sample) {
  $("#running").textContent = sample.running ? "running" : "not running";
  $("#running").className = "badge " + (sample.running ? "good" : "bad");
  const errors = [];
  for (const loop of sample.loops) {
    const row = $(`tr[data-loop="${CSS.escape(loop.name)}"]`);
    if (!row) continue;
    const cell = (column) => $(`td[data-col="${column}"]`, row);
    const state = $("span", cell("state"));
    state.textContent = loop.state;
    state.className = `badge state-${loop.state}`;
    cell("rate").textContent = loop.rate_hz.toFixed(1);
    cell("ticks").textContent = loop.ticks;
    cell("p50").textContent = loop.lateness_ms[0].toFixed(3);
    cell("p99").textContent = loop.lateness_ms[1].toFixed(3);
    cell("max").textContent = loop.lateness_ms[2].toFixed(3);
    cell("op99").textContent = loop.duration_p99_ms.toFixed(3);
    for (const column of ["overruns", "skipped", "restarts", "errors", "stalls"]) {
      cell(column).textContent = loop[column];
    }
    drawHistogram($("canvas", cell("histogram")), loop.histogram);
    if (loop.last_error) errors.push(`${loop.name}: last error: ${loop.last_error}`);
  }
  $("#loop-errors").textContent = errors.join("  ·  ");

  page.values = sample.fields;
  for (const [name, value] of Object.entries(sample.fields)) {
    const row = $(`tr[data-field="${CSS.escape(name)}"]`);
    if (!row) continue;
    $(".value", row).textContent = formatField(name, value);
    const box = $('input[type=checkbox]', row);
    if (box && !page.writing.has(name)) box.checked = Boolean(value);
    const history = page.history.get(name);
    if (history && typeof value === "number") {
      history.push([sample.time, value]);
      while (history.length && history[0][0] < sample.time - PLOT_SECONDS) history.shift();
    }
  }
  for (const group of page.plotGroups) drawPlot(group, sample.time);
  showDevices(sample.devices, sample.diagnostics_error);
}

function drawHistogram(canvas, counts) {
  const context = canvas.getContext("2d");
  const { width, height } = canvas;
  context.clearRect(0, 0, width, height);
  const bounds = page.hello.histogram_bounds_ms;
  const most = Math.max(1, ...counts);
  const barWidth = width / counts.length;
  counts.forEach((count, index) => {
    if (!count) return;
    const barHeight = Math.max(2, (Math.log1p(count) / Math.log1p(most)) * (height - 2));
    context.fillStyle = index < 7 ? "#2b8a3e" : index < 10 ? "#e67700" : "#c62828";
    context.fillRect(index * barWidth + 1, height - barHeight, barWidth - 2, barHeight);
  });
  canvas.title = counts
    .map((count, index) => `${index < bounds.length ? "≤ " + bounds[index] : "> " + bounds[bounds.length - 1]} ms: ${count}`)
    .join("\n");
}

function drawPlot(group, now) {
  const canvas = group.canvas;
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth, height = canvas.clientHeight;
  if (canvas.width !== Math.round(width * ratio)) {
    canvas.width = Math.round(width * ratio);
    canvas.height = Math.round(height * ratio);
  }
  const context = canvas.getContext("2d");
  context.setTransform(ratio, 0, 0, ratio, 0, 0);
  context.clearRect(0, 0, width, height);
  let low = Infinity, high = -Infinity, oldest = now;
  for (const name of group.names) {
    for (const [time, value] of page.history.get(name)) {
      low = Math.min(low, value); high = Math.max(high, value); oldest = Math.min(oldest, time);
    }
  }
  const span = Math.min(PLOT_SECONDS, Math.max(10, Math.ceil(now - oldest)));
  if (low === Infinity) return;
  if (high - low < 1e-9) { low -= 0.5; high += 0.5; }
  const pad = (high - low) * 0.08;
  low -= pad; high += pad;
  const left = 48, right = 6, top = 6, bottom = 16;
  const x = (time) => left + ((time - (now - span)) / span) * (width - left - right);
  const y = (value) => top + (1 - (value - low) / (high - low)) * (height - top - bottom);
  context.strokeStyle = "#dde1e6";
  context.fillStyle = "#6a7380";
  context.font = "11px system-ui, sans-serif";
  context.lineWidth = 1;
  const digits = Math.max(0, Math.min(6, 1 - Math.floor(Math.log10(high - low - 2 * pad))));
  for (const value of [low + pad, (low + high) / 2, high - pad]) {
    context.beginPath(); context.moveTo(left, y(value)); context.lineTo(width - right, y(value)); context.stroke();
    context.fillText(value.toFixed(digits), 2, y(value) + 4);
  }
  context.fillText(`-${span} s`, left, height - 3);
  context.fillText("now", width - right - 22, height - 3);
  group.names.forEach((name, index) => {
    const points = page.history.get(name);
    context.strokeStyle = PLOT_COLOURS[index % PLOT_COLOURS.length];
    context.lineWidth = 1.8;
    context.beginPath();
    points.forEach(([time, value], pointIndex) => {
      if (pointIndex === 0) context.moveTo(x(time), y(value)); else context.lineTo(x(time), y(value));
    });
    context.stroke();
  });
}

function showDevices(devices, failure) {
  const container = $("#devices");
  const names = Object.keys(devices);
  container.replaceChildren();
  if (failure) container.append(element("p", { class: "refused", text: failure }));
  if (!names.length) {
    container.append(element("p", { class: "empty", text: "the cart reports no devices" }));
    return;
  }
  for (const name of names) {
    const values = devices[name];
    const heading = element("div", {}, element("strong", { text: name }), " ");
    if ("state" in values) heading.append(element("span", { class: "badge", text: String(values.state) }));
    const list = element("dl");
    for (const [key, value] of Object.entries(values)) {
      if (key === "state") continue;
      list.append(element("dt", { text: key }), element("dd", { text: formatNumber(value) }));
    }
    container.append(element("div", { class: "device", "data-device": name }, heading, list));
  }
}

function showToast(toast) {
  const key = `${toast.loop}|${toast.text}`;
  const list = $("#toasts");
  let item = page.toasts.get(key);
  if (!item) {
    item = element("li");
    page.toasts.set(key, item);
  }
  item.className = `level-${toast.level}`;
  item.replaceChildren(
    element("span", { class: "when", text: new Date(toast.time * 1000).toLocaleTimeString() }),
    element("span", { class: "source", text: toast.loop ? `[${toast.loop}]` : "[cart]" }),
    element("span", { class: "text", text: toast.text }),
  );
  if (toast.count > 1) item.append(element("span", { class: "count", text: `×${toast.count}` }));
  list.prepend(item);
  while (list.children.length > 100) {
    const last = list.lastElementChild;
    for (const [oldKey, oldItem] of page.toasts) if (oldItem === last) page.toasts.delete(oldKey);
    last.remove();
  }
}

// --- writes ---

async function writeField(name, value) {
  const message = $("#write-message");
  const headers = { "Content-Type": "application/json" };
  if (token()) headers["X-Ladder-Token"] = token();
  let reply, body;
  page.writing.add(name);
  try {
    reply = await fetch(`/api/fields/${encodeURIComponent(name)}`, {
      method: "POST", headers, body: JSON.stringify({ value }),
    });
    body = await reply.json();
  } catch (error) {
    message.textContent = `${name}: not sent (${error})`;
    message.className = "refused";
    return;
  } finally {
    page.writing.delete(name);
  }
  if (reply.ok) {
    message.textContent = `${name} set to ${formatField(name, body.value)} (was ${formatField(name, body.previous)})`;
    message.className = "ok";
  } else {
    message.textContent = `refused: ${body.error}`;
    message.className = "refused";
    const box = $(`input[type=checkbox][data-write="${CSS.escape(name)}"]`);
    if (box) box.checked = Boolean(page.values[name]);
  }
}

// --- connection ---

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const socket = new WebSocket(`${scheme}://${location.host}/ws`);
  const badge = $("#connection");
  socket.onopen = () => {
    badge.textContent = "live";
    badge.className = "badge good";
    page.reconnectDelay = 500;
  };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "hello") {
      page.hello = message;
      $("#cart-name").textContent = message.cart;
      document.title = `${message.cart} · ladder`;
      buildLoops(message);
      buildFields(message);
      buildPlots(message);
      for (const toast of message.toasts) showToast(toast);
      showSample(message.sample);
    } else if (message.type === "sample" && page.hello) {
      showSample(message);
    } else if (message.type === "toast") {
      showToast(message);
    }
  };
  socket.onclose = () => {
    badge.textContent = "disconnected: retrying";
    badge.className = "badge bad";
    setTimeout(connect, page.reconnectDelay);
    page.reconnectDelay = Math.min(page.reconnectDelay * 2, 5000);
  };
}

function start() {
  const fromAddress = new URLSearchParams(location.hash.slice(1)).get("token");
  if (fromAddress) {
    sessionStorage.setItem("ladder-token", fromAddress);
    history.replaceState(null, "", location.pathname);
  }
  $("#token").value = token();
  $("#token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const value = $("#token").value.trim();
    if (value) sessionStorage.setItem("ladder-token", value); else sessionStorage.removeItem("ladder-token");
    showAccess();
  });
  showAccess();
  connect();
}

start();
