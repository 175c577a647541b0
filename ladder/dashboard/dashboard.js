// The ladder dashboard page: one WebSocket pushes the host's state; writes are POST requests
// that carry the token the ladder command printed. No framework, no build step.
//
// The page arrives with the host's state in #initial-state and draws it before the stream
// opens. <body> carries what the page shows, for people and tests alike: data-access (none,
// checking, writable, wrong), data-connection (snapshot, live, retrying) and data-sample-time
// (the host time of the last sample drawn).
"use strict";

const PLOT_COLOURS = ["#2457c5", "#d9480f", "#2b8a3e", "#862e9c", "#e67700", "#0b7285"];
const GOOD_STATES = new Set(["enabled", "operation_enabled", "online", "running", "ok", "operational", "ready"]);
const BAD_STATES = new Set(["fault", "offline", "error", "lost", "failed", "ended", "stopped_on_fault"]);
const WARN_STATES = new Set(["quick_stop", "quick_stop_active", "enabling", "recovering", "pre_operational", "restarting", "degraded"]);
const $ = (selector, root = document) => root.querySelector(selector);

const page = {
  hello: null,
  shape: "",              // cart, loops and fields of the page as built: rebuilt only when they change
  fields: new Map(),      // name -> declaration
  values: {},             // name -> latest value
  history: new Map(),     // plotted field name -> [[time, value or null], ...]
  historySeconds: 300,
  plotWindow: 60,         // seconds shown
  plotGroups: [],         // [{unit, names, canvas, span}]
  lastTime: null,         // host time of the last sample
  toasts: new Map(),      // text|loop -> element
  pending: new Map(),     // field -> host time of its accepted write (null while in flight)
  devices: new Map(),     // device -> its card's parts
  lastDevices: {},
  rawShown: new Set(),    // "device|key" whose raw value is shown instead of its text
  reconnectDelay: 500,
  streamed: false,        // the stream has been open before (a reconnect re-checks the token)
};

function token() { return sessionStorage.getItem("ladder-token") || ""; }

// --- write access ---

const ACCESS = {
  none: ["read-only", "readonly",
    "Read-only. To set upper_io fields, paste the write token the ladder command printed at start into “write token” above."],
  checking: ["checking token…", "readonly", "Checking the token…"],
  writable: ["token set: writes enabled", "writable", ""],
  wrong: ["wrong token: read-only", "bad",
    "That is not this dashboard's token. The ladder command prints it once at start (under systemd it is in the dashboard-PORT.token file it names)."],
  unknown: ["token not checked: read-only", "readonly", "The dashboard did not answer the token check; retry with “use”."],
};

function showAccess(state) {
  const [text, style, hint] = ACCESS[state];
  document.body.dataset.access = state;
  $("#access").textContent = text;
  $("#access").className = `badge ${style}`;
  $("#access-hint").textContent = hint;
}

async function checkToken() {
  if (!token()) { showAccess("none"); return; }
  showAccess("checking");
  try {
    const reply = await fetch("/api/token", { method: "POST", headers: { "X-Ladder-Token": token() } });
    showAccess(reply.ok ? "writable" : reply.status === 403 ? "wrong" : reply.status === 401 ? "none" : "unknown");
  } catch (error) {
    showAccess("unknown");
  }
}

// --- formatting ---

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
  // null: unknown (a lower IO field whose device is lost), never shown as 0
  if (typeof value !== "number") return value === null || value === undefined ? "—" : String(value);
  if (Number.isInteger(value)) return String(value);
  const size = Math.abs(value);
  if (size >= 1000) return value.toFixed(0);
  if (size >= 100) return value.toFixed(1);
  if (size > 0 && size < 0.001) return value.toExponential(2);
  return value.toFixed(digits);
}

function formatField(name, value) {
  const field = page.fields.get(name);
  if (field && field.type === "float" && typeof value === "number") return value.toFixed(3);
  return formatNumber(value);
}

const withUnit = (text, unit) => (unit ? `${text} ${unit}` : text);
const ms = (value) => `${value.toFixed(3)} ms`;
const isDescribed = (value) => value !== null && typeof value === "object" && !Array.isArray(value);

function stateClass(text) {
  const name = String(text).toLowerCase().replace(/[\s-]+/g, "_");
  if (GOOD_STATES.has(name)) return "good";
  if (BAD_STATES.has(name)) return "bad";
  if (WARN_STATES.has(name)) return "warn";
  return "";
}

// --- building the page from a hello ---

function applyHello(hello) {
  page.hello = hello;
  const shape = JSON.stringify([hello.cart, hello.loops, hello.fields]);
  if (shape !== page.shape) {
    page.shape = shape;
    $("#cart-name").textContent = hello.cart;
    document.title = `${hello.cart} · ladder`;
    buildLoops(hello);
    buildFields(hello);
    buildPlots(hello);
  }
  loadHistory(hello.history);
  for (const toast of hello.toasts) showToast(toast);
  showSample(hello.sample);
}

function buildLoops(hello) {
  const body = $("#loops tbody");
  body.replaceChildren();
  for (const loop of hello.loops) {
    const row = element("tr", { "data-loop": loop.name });
    row.append(element("td", {}, loop.name, element("span", { class: "interval", text: `every ${loop.interval_ms} ms` })));
    row.append(element("td", { "data-col": "state" }, element("span", { class: "badge" })));
    for (const column of ["rate", "ticks", "p50", "p99", "max"]) {
      row.append(element("td", { class: "num", "data-col": column }));
    }
    const histogram = element("canvas", { class: "histogram", width: "150", height: "24" });
    row.append(element("td", { class: "optional", "data-col": "histogram" }, histogram));
    for (const column of ["op99", "overruns", "skipped", "restarts", "errors", "stalls"]) {
      const optional = column === "skipped" || column === "stalls" ? " optional" : column === "op99" ? " wide" : "";
      row.append(element("td", { class: `num${optional}`, "data-col": column }));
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
    row.append(element("td", { class: "num" }, element("span", { class: "value" }),
      element("span", { class: "unit", text: field.unit || "" }),
      // a stale field's last written value, greyed beside what the cart reads
      element("span", { class: "last-written", title: "last written; the field reads its default since it went stale" })));
    let range = "";
    if (field.minimum !== null || field.maximum !== null) {
      range = `${field.minimum ?? "−∞"} … ${field.maximum ?? "∞"}`;
    }
    const rangeCell = element("td", { class: "kind", text: range });
    if (field.stale_after_ms !== null && field.stale_after_ms !== undefined) {
      rangeCell.append(element("span", { class: "stale-after",
        text: `stale after ${formatNumber(field.stale_after_ms)} ms`,
        title: "with no write for this long, the field reads its default until the next write" }));
    }
    row.append(rangeCell);
    const cell = element("td", { class: "set" });
    if (field.writable) cell.append(writeControl(field));
    row.append(cell);
    body.append(row);
  }
}

function writeControl(field) {
  if (field.type === "bool") {
    const box = element("input", { type: "checkbox", "data-write": field.name, "aria-label": `set ${field.name}` });
    box.addEventListener("change", () => writeField(field.name, box.checked));
    return element("label", { class: "write" }, box);
  }
  const form = element("form", { class: "write", "data-write": field.name, autocomplete: "off" });
  const input = element("input", { type: "text", name: "value", placeholder: field.unit || field.type,
    "aria-label": `new value of ${field.name}` });
  form.append(input, element("button", { type: "submit", text: "set" }));
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    writeField(field.name, input.value);
  });
  return form;
}

// --- plots ---

function buildPlots(hello) {
  const groups = new Map();
  for (const field of hello.fields) {
    if (!field.plotted) continue;
    const key = field.unit ? `unit:${field.unit}` : `field:${field.name}`;
    if (!groups.has(key)) groups.set(key, { unit: field.unit || "", names: [], span: 0 });
    const group = groups.get(key);
    group.names.push(field.name);
    if (field.minimum !== null && field.maximum !== null) {
      group.span = Math.max(group.span, field.maximum - field.minimum);
    }
  }
  const container = $("#plots");
  container.replaceChildren();
  page.plotGroups = [];
  for (const group of groups.values()) {
    const canvas = element("canvas");
    const legend = element("div", { class: "legend" });
    group.names.forEach((name, index) => {
      const swatch = element("i");
      swatch.style.background = PLOT_COLOURS[index % PLOT_COLOURS.length];
      legend.append(element("span", {}, swatch, name));
    });
    const title = group.unit || group.names[0];
    container.append(element("div", { class: "plot", "data-plot": title }, canvas, legend));
    page.plotGroups.push({ ...group, canvas, title });
  }
  if (!page.plotGroups.length) container.append(element("p", { class: "empty", text: "no plotted fields" }));
  $("#plots-window").textContent = page.plotGroups.length ? `last ${page.plotWindow / 60} min` : "";
}

function loadHistory(history) {
  if (!history) return;
  page.historySeconds = history.seconds;
  for (const group of page.plotGroups) for (const name of group.names) page.history.set(name, []);
  history.fields.forEach((name, index) => {
    if (!page.history.has(name)) return;
    page.history.set(name, history.points.map((point) => [point[0], point[index + 1]]));
  });
}

function niceStep(rough) {
  const power = 10 ** Math.floor(Math.log10(rough));
  const fraction = rough / power;
  return (fraction <= 1 ? 1 : fraction <= 2 ? 2 : fraction <= 5 ? 5 : 10) * power;
}

// The values' range, widened to a minimum span so that noise on a steady value stays flat:
// a tenth of the fields' declared range, and a tenth of the values' size (1.0 rad/s spans
// at least 0.95-1.05, not 1.0000-1.0016).
function valueRange(group, low, high) {
  let span = Math.max(group.span * 0.1, Math.max(Math.abs(low), Math.abs(high)) * 0.1);
  if (!(span > 0)) span = 1;
  if (high - low < span) {
    const middle = (high + low) / 2;
    low = middle - span / 2;
    high = middle + span / 2;
  }
  const step = niceStep((high - low) / 4);
  return { low: Math.floor(low / step) * step, high: Math.ceil(high / step) * step, step };
}

function drawPlot(group, now) {
  const canvas = group.canvas;
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth, height = canvas.clientHeight;
  if (!width || !height) return;
  if (canvas.width !== Math.round(width * ratio) || canvas.height !== Math.round(height * ratio)) {
    canvas.width = Math.round(width * ratio);
    canvas.height = Math.round(height * ratio);
  }
  const context = canvas.getContext("2d");
  context.setTransform(ratio, 0, 0, ratio, 0, 0);
  context.clearRect(0, 0, width, height);
  const window_ = page.plotWindow;
  const start = now - window_;
  let low = Infinity, high = -Infinity, points = 0;
  for (const name of group.names) {
    for (const [time, value] of page.history.get(name) || []) {
      if (time < start || value === null) continue;
      low = Math.min(low, value); high = Math.max(high, value); points += 1;
    }
  }
  canvas.parentElement.dataset.points = String(points);
  context.font = "11px system-ui, sans-serif";
  context.fillStyle = "#6a7380";
  const left = 58, right = 8, top = group.unit ? 8 : 16, bottom = 20;
  if (!group.unit) context.fillText(group.title, left, 11);  // else every axis label names the unit
  if (low === Infinity) {
    context.fillText("no values yet", left, top + 20);
    return;
  }
  const range = valueRange(group, low, high);
  const x = (time) => left + ((time - start) / window_) * (width - left - right);
  const y = (value) => top + (1 - (value - range.low) / (range.high - range.low)) * (height - top - bottom);
  const digits = Math.max(0, Math.min(6, -Math.floor(Math.log10(range.step) + 1e-9)));
  context.strokeStyle = "#dde1e6";
  context.lineWidth = 1;
  for (let value = range.low; value <= range.high + range.step / 2; value += range.step) {
    const row = Math.round(y(value)) + 0.5;
    context.beginPath(); context.moveTo(left, row); context.lineTo(width - right, row); context.stroke();
    const shown = Math.abs(value) < range.step / 1e6 ? 0 : value;  // never "-0.0"
    context.fillText(withUnit(shown.toFixed(digits), group.unit), 2, row + 4);
  }
  const tick = window_ <= 60 ? 10 : 60;
  for (let ago = 0; ago <= window_; ago += tick) {
    const column = Math.round(x(now - ago)) + 0.5;
    context.beginPath(); context.moveTo(column, top); context.lineTo(column, height - bottom); context.stroke();
    const label = ago === 0 ? "now" : tick === 60 ? `−${ago / 60} min` : `−${ago} s`;
    context.fillText(label, Math.min(column - 8, width - right - 22), height - 4);
  }
  group.names.forEach((name, index) => {
    context.strokeStyle = PLOT_COLOURS[index % PLOT_COLOURS.length];
    context.lineWidth = 1.8;
    context.beginPath();
    let drawing = false;
    for (const [time, value] of page.history.get(name) || []) {
      if (time < start || value === null) { drawing = false; continue; }
      if (drawing) context.lineTo(x(time), y(value)); else context.moveTo(x(time), y(value));
      drawing = true;
    }
    context.stroke();
  });
}

function drawPlots() {
  if (page.lastTime !== null) for (const group of page.plotGroups) drawPlot(group, page.lastTime);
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
    cell("rate").textContent = `${loop.rate_hz.toFixed(1)} Hz`;
    cell("ticks").textContent = loop.ticks;
    cell("p50").textContent = ms(loop.lateness_ms[0]);
    cell("p99").textContent = ms(loop.lateness_ms[1]);
    cell("max").textContent = ms(loop.lateness_ms[2]);
    cell("op99").textContent = ms(loop.duration_p99_ms);
    for (const column of ["overruns", "skipped", "restarts", "errors", "stalls"]) {
      cell(column).textContent = loop[column];
    }
    drawHistogram($("canvas", cell("histogram")), loop.histogram);
    if (loop.last_error) errors.push(`${loop.name}: last error: ${loop.last_error}`);
  }
  $("#loop-errors").textContent = errors.join("  ·  ");

  page.values = sample.fields;
  for (const [name, value] of Object.entries(sample.fields)) {
    const history = page.history.get(name);
    if (history && sample.running) {
      history.push([sample.time, typeof value === "number" ? value : null]);
      while (history.length && history[0][0] < sample.time - page.historySeconds) history.shift();
    }
    if (page.pending.has(name)) {
      const written = page.pending.get(name);
      if (written === null || sample.time < written) continue;  // older than the write: keep the write's value
      page.pending.delete(name);
    }
    showFieldValue(name, value);
  }
  showFreshness(sample.freshness || {});
  page.lastTime = sample.time;
  drawPlots();
  showDevices(sample.devices, sample.diagnostics_error);
  document.body.dataset.sampleTime = String(sample.time);
}

function showFieldValue(name, value) {
  const row = $(`tr[data-field="${CSS.escape(name)}"]`);
  if (!row) return;
  $(".value", row).textContent = formatField(name, value);
  const box = $("input[type=checkbox]", row);
  if (box) box.checked = Boolean(value);
}

function showFreshness(freshness) {
  for (const [name, state] of Object.entries(freshness)) {
    const row = $(`tr[data-field="${CSS.escape(name)}"]`);
    if (!row) continue;
    row.dataset.stale = String(state.stale);
    $(".last-written", row).textContent = state.stale && state.last_written !== null
      ? `stale; last written ${formatField(name, state.last_written)}` : "";
  }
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

// --- devices ---

function rawText(value) {
  const raw = value.value;
  let text = formatNumber(raw);
  if (Number.isInteger(raw) && raw >= 0) text += ` = 0x${raw.toString(16).toUpperCase().padStart(4, "0")}`;
  return withUnit(text, value.unit);
}

function valueText(value) {
  if (Array.isArray(value)) return value.length ? value.map((item) => formatNumber(item)).join("\n") : "none";
  if (isDescribed(value)) return value.text ?? withUnit(formatNumber(value.value), value.unit);
  return formatNumber(value);
}

// Rows and cards are kept and updated in place, so a click on a value is not lost to the next sample.
function fillValue(cell, device, key, value) {
  const decoded = isDescribed(value) && value.text !== undefined;
  const shownRaw = decoded && page.rawShown.has(`${device}|${key}`);
  const text = shownRaw ? rawText(value) : valueText(value);
  const className = decoded ? (shownRaw ? "decoded raw" : "decoded") : "";
  const title = decoded ? (shownRaw ? `${value.text} (click for the text)` : `raw ${rawText(value)} (click to show)`) : "";
  if (cell.textContent !== text) cell.textContent = text;
  if (cell.className !== className) cell.className = className;
  if (cell.title !== title) cell.title = title;
}

function showRows(list, rows, device, keys, values) {
  const wanted = new Set(keys);
  for (const [key, [term, cell]] of rows) {
    if (!wanted.has(key)) { term.remove(); cell.remove(); rows.delete(key); }
  }
  let previous = null;
  for (const key of keys) {
    let pair = rows.get(key);
    if (!pair) {
      pair = [element("dt", { text: key }), element("dd", { "data-key": key })];
      rows.set(key, pair);
    }
    const [term, cell] = pair;
    fillValue(cell, device, key, values[key]);
    const expected = previous ? previous.nextElementSibling : list.firstElementChild;
    if (expected !== term) list.insertBefore(term, expected);
    if (term.nextElementSibling !== cell) list.insertBefore(cell, term.nextElementSibling);
    previous = cell;
  }
}

function deviceCard(name) {
  const parts = {
    state: element("span", { class: "badge" }),
    summary: element("dl", { class: "summary" }),
    rest: element("dl"),
    toggle: element("summary"),
    summaryRows: new Map(),
    restRows: new Map(),
  };
  parts.details = element("details", {}, parts.toggle, parts.rest);
  parts.card = element("div", { class: "device", "data-device": name },
    element("div", { class: "device-head" }, element("strong", { text: name }), parts.state),
    parts.summary, parts.details);
  parts.card.addEventListener("click", (event) => {
    const cell = event.target.closest("dd.decoded");
    if (!cell) return;
    const key = `${name}|${cell.dataset.key}`;
    if (page.rawShown.has(key)) page.rawShown.delete(key); else page.rawShown.add(key);
    fillValue(cell, name, cell.dataset.key, page.lastDevices[name][cell.dataset.key]);
  });
  return parts;
}

function showDevices(devices, failure) {
  page.lastDevices = devices;
  const container = $("#devices");
  const names = Object.keys(devices);
  for (const [name, parts] of page.devices) {
    if (!(name in devices)) { parts.card.remove(); page.devices.delete(name); }
  }
  const note = $("#devices-note");
  note.textContent = failure || (names.length ? "" : "the cart reports no devices");
  note.className = failure ? "refused" : "empty";
  names.forEach((name, index) => {
    const values = devices[name];
    let parts = page.devices.get(name);
    if (!parts) {
      parts = deviceCard(name);
      page.devices.set(name, parts);
    }
    if (container.children[index] !== parts.card) container.insertBefore(parts.card, container.children[index] || null);
    if ("state" in values) {
      const state = values.state;
      parts.state.textContent = valueText(state);
      parts.state.className = `badge ${stateClass(isDescribed(state) ? state.text ?? state.value : state)}`;
      parts.state.title = isDescribed(state) ? `raw ${rawText(state)}` : "";
      parts.state.hidden = false;
    } else {
      parts.state.hidden = true;
    }
    const first = (values.summary || []).filter((key) => key !== "state" && key in values);
    const shown = new Set(["state", "summary", ...first]);
    const others = Object.keys(values).filter((key) => !shown.has(key));
    showRows(parts.summary, parts.summaryRows, name, first, values);
    showRows(parts.rest, parts.restRows, name, others, values);
    const label = `details (${others.length})`;
    if (parts.toggle.textContent !== label) parts.toggle.textContent = label;
    parts.details.hidden = !others.length;
  });
}

// --- toasts ---

function showToast(toast) {
  const key = `${toast.loop}|${toast.text}`;
  const list = $("#toasts");
  $("#toasts-note").hidden = true;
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
  page.pending.set(name, null);  // samples leave the control alone until the write is answered
  try {
    reply = await fetch(`/api/fields/${encodeURIComponent(name)}`, {
      method: "POST", headers, body: JSON.stringify({ value }),
    });
    body = await reply.json();
  } catch (error) {
    page.pending.delete(name);
    showFieldValue(name, page.values[name]);
    message.textContent = `${name}: not sent (${error})`;
    message.className = "refused";
    return;
  }
  if (reply.ok) {
    page.pending.set(name, body.time);  // until a sample taken after the write arrives
    showFieldValue(name, body.value);
    message.textContent = `${name} set to ${formatField(name, body.value)} (was ${formatField(name, body.previous)})`;
    message.className = "ok";
  } else {
    page.pending.delete(name);
    showFieldValue(name, page.values[name]);
    message.textContent = `refused: ${body.error}`;
    message.className = "refused";
    if (reply.status === 401 || reply.status === 403) checkToken();
  }
}

// --- connection ---

function showConnection(state, text) {
  document.body.dataset.connection = state;
  $("#connection").textContent = text;
  $("#connection").className = "badge " + (state === "live" ? "good" : state === "snapshot" ? "" : "bad");
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const socket = new WebSocket(`${scheme}://${location.host}/ws`);
  socket.onopen = () => {
    showConnection("live", "live");
    if (page.streamed && token()) checkToken();  // a restarted host has a new token
    page.streamed = true;
    page.reconnectDelay = 500;
  };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "hello") applyHello(message);
    else if (message.type === "sample" && page.hello) showSample(message);
    else if (message.type === "toast") showToast(message);
  };
  socket.onclose = () => {
    showConnection("retrying", "disconnected: retrying");
    setTimeout(connect, page.reconnectDelay);
    page.reconnectDelay = Math.min(page.reconnectDelay * 2, 5000);
  };
}

function choosePlotWindow(button) {
  page.plotWindow = Number(button.dataset.seconds);
  for (const other of document.querySelectorAll("#plot-windows button")) other.classList.toggle("chosen", other === button);
  $("#plots-window").textContent = page.plotGroups.length ? `last ${page.plotWindow / 60} min` : "";
  drawPlots();
}

// An address ending in #token=... (as a person may be sent it) sets the token and drops it from the address.
function tokenFromAddress() {
  const fromAddress = new URLSearchParams(location.hash.slice(1)).get("token");
  if (!fromAddress) return false;
  sessionStorage.setItem("ladder-token", fromAddress);
  history.replaceState(null, "", location.pathname);
  $("#token").value = token();
  return true;
}

function start() {
  tokenFromAddress();
  window.addEventListener("hashchange", () => { if (tokenFromAddress()) checkToken(); });
  $("#token").value = token();
  $("#token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const value = $("#token").value.trim();
    if (value) sessionStorage.setItem("ladder-token", value); else sessionStorage.removeItem("ladder-token");
    checkToken();
  });
  for (const button of document.querySelectorAll("#plot-windows button")) {
    button.addEventListener("click", () => choosePlotWindow(button));
  }
  window.addEventListener("resize", drawPlots);
  const initial = $("#initial-state").textContent.trim();
  if (initial) {
    applyHello(JSON.parse(initial));
    showConnection("snapshot", `as of ${new Date(page.lastTime * 1000).toLocaleTimeString()}`);
  }
  checkToken();
  connect();
}

start();
