// vlloc serve's page: a conversation about where a person is, answered and drawn by one
// POST /map (/locate's answer and the SVG of `vlloc locate --map`). No framework, nothing from
// elsewhere; every text from a request or an answer goes in as text, never as markup.
"use strict";

const TOP = 5;
const SUGGESTIONS = 3;
const $ = (id) => document.getElementById(id);
const state = { turns: [], scan: null, panoramas: false, asked: 0 };

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

const percent = (p) => `${(100 * p).toFixed(p >= 0.095 ? 0 : 1)} %`;
const imageUrl = (kind, view) =>
  `/${kind}/${encodeURIComponent(state.scan)}/${encodeURIComponent(view)}`;

function status(text, error) {
  const s = $("status");
  s.textContent = text;
  s.classList.toggle("error", Boolean(error));
}

async function call(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const response = await fetch(path, init);
  const text = await response.text();
  let json = null;
  try { json = JSON.parse(text); } catch (e) { /* reported below */ }
  if (!response.ok || json === null) {
    throw new Error(json && json.error ? json.error : `${path}: HTTP ${response.status}`);
  }
  return json;
}

async function loadScans() {
  const { scans, panoramas } = await call("GET", "/scans");
  state.panoramas = panoramas;
  const select = $("scan");
  select.replaceChildren();
  for (const s of scans) {
    const levels = s.levels > 1 ? `, ${s.levels} levels` : "";
    select.append(el("option", { value: s.scan, text: `${s.scan} (${s.views} views${levels})` }));
  }
  state.scan = scans.length ? scans[0].scan : null;
  if (!scans.length) status("The index has no scans yet.", true);
}

function roomName(room) {
  return room.type ? room.type : `view ${room.best_view} (no room)`;
}
function roomWhere(room) {
  return room.level === null || room.level === undefined
    ? roomName(room) : `${roomName(room)} on level ${room.level}`;
}

function showRoom(answer) {
  const box = $("room");
  box.replaceChildren();
  const top = answer.rooms[0];
  if (!top) return;
  if (!answer.ambiguous) {
    box.append(el("strong", { text: roomWhere(top) }), `, ${percent(top.probability)}`);
    return;
  }
  const close = answer.rooms.filter((r) => r.probability >= 0.5 * top.probability);
  const same = top.type && close.every((r) => r.type === top.type);
  const kind = same ? (top.type.endsWith("s") ? top.type : `${top.type}s`) : "rooms";
  box.append(el("strong", { text: `${close.length} ${kind} match` }));
  const list = close.map((r) => `${roomWhere(r)} ${percent(r.probability)}`).join(" · ");
  box.append(el("span", { class: "also", text: list }));
}

function showTurns(answer) {
  const list = $("turns");
  list.replaceChildren();
  state.turns.forEach((said, i) => {
    const parts = el("ul", { class: "parts" });
    for (const part of answer.turns.filter((t) => t.part_of === i)) {
      const against = part.evidence === "against";
      const tag = el("span", { class: against ? "tag against" : "tag", text: against ? "against" : "for" });
      const what = against ? `said not to be there: “${part.text}”` : `“${part.text}”`;
      const alone = part.top_view ? ` → alone, best view ${part.top_view}` : "";
      parts.append(el("li", {}, tag, what + alone));
    }
    list.append(el("li", {}, el("span", { class: "said", text: said }), parts));
  });
}

function showGuesses(answer, map) {
  const list = $("guesses");
  list.replaceChildren();
  $("guesses-title").hidden = answer.results.length === 0;
  answer.results.forEach((hit, i) => {
    const d = map.distances[i];
    const away = i === 0 ? "best guess" : d === null ? "unreachable from #1" : `${d.toFixed(1)} m from #1`;
    const picture = state.panoramas
      ? el("img", { src: imageUrl("thumbnail", hit.view), alt: `panorama of view ${hit.view}`, loading: "lazy" })
      : el("span", { class: "noimg", text: "no panorama" });
    const words = el("span", {},
      el("span", { class: "rank", text: `#${hit.rank}` }),
      el("span", { class: "view", text: hit.view, title: hit.view }),
      el("span", { class: "facts", text: `${percent(hit.probability)} · ${hit.region || "no room"} · ${away}` }));
    const button = el("button", { type: "button", "data-view": hit.view, "data-rank": String(hit.rank) }, picture, words);
    button.addEventListener("click", () => choose(hit.view));
    list.append(el("li", {}, button));
  });
}

function showMap(map) {
  const doc = new DOMParser().parseFromString(map.svg, "image/svg+xml");
  const svg = document.importNode(doc.documentElement, true);
  svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", `map of scan ${map.scan}: views by probability, top guesses numbered`);
  for (const circle of svg.querySelectorAll("circle[data-view]")) {
    const view = circle.getAttribute("data-view");
    circle.addEventListener("click", () => choose(view));
    if (circle.hasAttribute("data-rank")) {
      circle.setAttribute("tabindex", "0");
      circle.setAttribute("role", "button");
      circle.setAttribute("aria-label", `guess ${circle.getAttribute("data-rank")}: view ${view}`);
      circle.addEventListener("keydown", (e) => {
        if (e.key === "Enter" || e.key === " ") { e.preventDefault(); choose(view); }
      });
    }
  }
  $("map").replaceChildren(svg);
  $("map-hint").hidden = true;
  state.order = map.order;
}

function choose(view) {
  const rank = state.order ? state.order.indexOf(view) + 1 : 0;
  for (const c of document.querySelectorAll("#map circle.chosen, #guesses button.chosen")) c.classList.remove("chosen");
  for (const c of document.querySelectorAll(`[data-view="${CSS.escape(view)}"]`)) c.classList.add("chosen");
  const figure = $("pano");
  const img = $("pano-img");
  const cap = $("pano-cap");
  const of = state.order ? ` of ${state.order.length}` : "";
  cap.textContent = `view ${view}: rank ${rank || "?"}${of}`;
  figure.dataset.view = view;
  figure.dataset.rank = String(rank);
  if (state.panoramas) {
    img.hidden = false;
    img.alt = `panorama of view ${view}`;
    img.src = imageUrl("panorama", view);
  } else {
    img.hidden = true;
    img.removeAttribute("src");
    cap.textContent += " (the server was started without --data: no panoramas)";
  }
  figure.hidden = false;
}

// The questions vlloc suggests, each with Yes and No: an answer is a turn in words, read by
// the same engine as anything typed ("No, I can't see a table." is a negation).
function showSuggestions(answer) {
  const box = $("ask");
  box.replaceChildren();
  const suggestions = answer.suggestions || [];
  if (!suggestions.length) return;
  box.append(el("h3", {}, "Ask next"));
  const list = el("ul", { class: "questions" });
  for (const s of suggestions) {
    const room = s.question.startsWith("Are you in");
    const yes = room ? `Yes, I'm in ${s.phrase}.` : `Yes, I can see ${s.phrase}.`;
    const no = room ? `No, I'm not in ${s.phrase}.` : `No, I can't see ${s.phrase}.`;
    const button = (label, turn) => {
      const b = el("button", { type: "button", class: "answer", "data-turn": turn }, label);
      b.addEventListener("click", () => ask(turn));
      return b;
    };
    list.append(
      el("li", { "data-category": s.category },
        el("span", { class: "question" }, s.question),
        el("span", { class: "gain" }, ` ${s.gain_bits.toFixed(2)} bits`),
        el("span", { class: "answers" }, button("Yes", yes), button("No", no))),
    );
  }
  box.append(list);
}

async function ask(said) {
  const input = $("text");
  const text = (typeof said === "string" ? said : input.value).trim();
  if (!text || !state.scan) return;
  state.turns.push(text);
  const asked = ++state.asked;
  const body = { turns: state.turns.slice(), scan: state.scan, top: TOP };
  input.disabled = true;
  $("send").disabled = true;
  status(`Locating (${state.turns.length} turn${state.turns.length > 1 ? "s" : ""})…`);
  try {
    // One request: /map answers with the drawing and /locate's own document.
    const map = await call("POST", "/map", { ...body, suggest: SUGGESTIONS });
    const answer = map.answer;
    if (asked !== state.asked) return;
    input.value = "";
    showTurns(answer);
    showRoom(answer);
    showSuggestions(answer);
    showGuesses(answer, map);
    showMap(map);
    $("pano").hidden = true;
    const ms = answer.timings ? ` in ${Math.round(answer.timings.total_ms)} ms` : "";
    status(`Answered${ms}. Say more to narrow it down, or start over.`);
    document.body.dataset.answered = String(state.turns.length);
  } catch (e) {
    if (asked !== state.asked) return;
    state.turns.pop();
    status(e.message, true);
  } finally {
    if (asked === state.asked) {
      input.disabled = false;
      $("send").disabled = false;
      input.focus();
    }
  }
}

function restart() {
  state.turns = [];
  state.order = null;
  state.asked++;
  for (const id of ["turns", "room", "ask", "guesses", "map"]) $(id).replaceChildren();
  $("guesses-title").hidden = true;
  $("map-hint").hidden = false;
  $("pano").hidden = true;
  $("text").value = "";
  $("text").disabled = false;
  $("send").disabled = false;
  delete document.body.dataset.answered;
  status("");
  $("text").focus();
}

document.addEventListener("DOMContentLoaded", async () => {
  $("text").addEventListener("keydown", (e) => {
    if (e.key === "Enter") { e.preventDefault(); ask(); }
  });
  $("send").addEventListener("click", () => ask());
  $("restart").addEventListener("click", restart);
  $("scan").addEventListener("change", (e) => { state.scan = e.target.value; restart(); });
  try {
    await loadScans();
    document.body.dataset.ready = "1";
  } catch (e) {
    status(`Cannot list the scans: ${e.message}`, true);
  }
  $("text").focus();
});
