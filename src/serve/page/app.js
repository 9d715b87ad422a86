// vlloc serve's page: a conversation about where a person is, kept by the server as a session
// (POST /sessions, then one POST /sessions/{id}/turns a turn, with "map": true so that the
// answer comes with the SVG of `vlloc locate --map`). Each turn says which suggested question
// it replies to ("asked"), so "No, I can't see a mirror." or a typed "no" is read as the reply
// to that question, not as a description. No framework, nothing from elsewhere; every text
// from a request or an answer goes in as text, never as markup.
"use strict";

const TOP = 5;
const SUGGESTIONS = 3;
const $ = (id) => document.getElementById(id);
// turns: what was said, each { text, asked, question } (asked: the category of the question
// it replies to, or null), kept so that a session the server dropped can be told them again.
// session: the server's id of the conversation (null until the first turn). suggestions: the
// questions shown. epoch: bumped by start over, so that a late answer to an earlier
// conversation is dropped. busy: a turn is on its way (one at a time, so the page's turns
// and the session's stay the same).
const state = {
  turns: [], scan: null, panoramas: false, session: null, suggestions: [], order: null,
  epoch: 0, busy: false,
};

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
  if (response.status === 204) return null;
  const text = await response.text();
  let json = null;
  try { json = JSON.parse(text); } catch (e) { /* reported below */ }
  if (!response.ok || json === null) {
    const error = new Error(json && json.error ? json.error : `${path}: HTTP ${response.status}`);
    error.status = response.status;
    throw error;
  }
  return json;
}

const sessionPath = (id) => `/sessions/${encodeURIComponent(id)}`;
const turnBody = (turn) => (turn.asked ? { text: turn.text, asked: turn.asked } : { text: turn.text });

// Deletes a session the page has left; a failure is harmless (the server forgets it when idle).
function forget(id) {
  call("DELETE", sessionPath(id)).catch(() => {});
}

// A new session about the scan, told the turns said so far (none when the conversation
// starts; all of them when the server had dropped the last one). It becomes the page's only
// once it holds them all, so a failure halfway leaves no half-told session behind.
async function openSession(epoch) {
  const { id } = await call("POST", "/sessions", { scan: state.scan, top: TOP, suggest: SUGGESTIONS });
  try {
    for (const turn of state.turns) await call("POST", `${sessionPath(id)}/turns`, turnBody(turn));
  } catch (e) {
    forget(id);
    throw e;
  }
  if (epoch !== state.epoch) {
    forget(id);
    throw new Error("the conversation was started over");
  }
  state.session = id;
  document.body.dataset.session = id;
}

function dropSession() {
  state.session = null;
  delete document.body.dataset.session;
}

// Says `turn` in the conversation's session; returns /map's document for all turns so far. A
// session the server no longer has (404: unused for too long, or the oldest of too many) is
// started again with the turns so far, and `notes` gets the sentence that says so.
async function sendTurn(turn, epoch, notes) {
  const post = () => call("POST", `${sessionPath(state.session)}/turns`, { ...turnBody(turn), map: true });
  if (!state.session) await openSession(epoch);
  try {
    return await post();
  } catch (e) {
    if (e.status !== 404 || epoch !== state.epoch) throw e;
    const n = state.turns.length;
    notes.push(`The server no longer had this conversation (it drops one unused for a while, ` +
      `or the oldest when it holds too many), so it was started again with the ${n} earlier ` +
      `turn${n === 1 ? "" : "s"}.`);
    dropSession();
    await openSession(epoch);
    return post();
  }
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

// How the engine read each part of a turn: a description ("for"), something said not to be
// there ("against"), or a yes to the question asked ("present").
const READINGS = {
  for: { tag: "for", what: (text) => `“${text}”` },
  against: { tag: "against", what: (text) => `said not to be there: “${text}”` },
  present: { tag: "yes", what: (text) => `said to be in view: “${text}”` },
};

function showTurns(answer) {
  const list = $("turns");
  list.replaceChildren();
  state.turns.forEach((turn, i) => {
    const parts = el("ul", { class: "parts" });
    for (const part of answer.turns.filter((t) => t.part_of === i)) {
      const reading = READINGS[part.evidence] || READINGS.for;
      const tag = el("span", { class: `tag ${part.evidence}`, text: reading.tag });
      const alone = part.top_view ? ` → alone, best view ${part.top_view}` : "";
      parts.append(el("li", {}, tag, reading.what(part.text) + alone));
    }
    const said = el("span", { class: "said", text: turn.text });
    const replying = turn.question ? el("span", { class: "replying", text: `to “${turn.question}”` }) : "";
    list.append(el("li", { "data-asked": turn.asked || "" }, said, replying, parts));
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

// The questions vlloc suggests, each with Yes and No: an answer is a turn in words that
// names its question ("asked"), so the server reads it as the reply to that one. A typed turn
// replies to the first question, as the server would read it too ("no, I don't see one").
function showSuggestions(answer) {
  const box = $("ask");
  box.replaceChildren();
  const suggestions = answer.suggestions || [];
  state.suggestions = suggestions;
  if (!suggestions.length) return;
  box.append(el("h3", {}, "Ask next ", el("span", { class: "hint", text: "(a typed yes or no answers the first)" })));
  const list = el("ul", { class: "questions" });
  for (const s of suggestions) {
    const room = s.question.startsWith("Are you in");
    const yes = room ? `Yes, I'm in ${s.phrase}.` : `Yes, I can see ${s.phrase}.`;
    const no = room ? `No, I'm not in ${s.phrase}.` : `No, I can't see ${s.phrase}.`;
    const button = (label, text) => {
      const b = el("button", { type: "button", class: "answer", "data-turn": text }, label);
      b.addEventListener("click", () => ask({ text, asked: s.category, question: s.question }));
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

function setBusy(busy) {
  state.busy = busy;
  $("text").disabled = busy;
  $("send").disabled = busy;
  for (const b of document.querySelectorAll("#ask .answer")) b.disabled = busy;
}

// Says a turn: a click's { text, asked, question }, or what is typed (replying to the first
// question shown, if any).
async function ask(clicked) {
  if (state.busy || !state.scan) return;
  const input = $("text");
  const first = state.suggestions[0];
  const turn = clicked || { text: input.value.trim(), asked: first ? first.category : null, question: null };
  if (!turn.text) return;
  const epoch = state.epoch;
  const n = state.turns.length + 1;
  setBusy(true);
  status(`Locating (${n} turn${n > 1 ? "s" : ""})…`);
  const notes = [];
  try {
    // One request a turn: the session answers with the drawing and /locate's own document.
    const map = await sendTurn(turn, epoch, notes);
    if (epoch !== state.epoch) return;
    state.turns.push(turn);
    const answer = map.answer;
    if (!clicked) input.value = "";
    showTurns(answer);
    showRoom(answer);
    showSuggestions(answer);
    showGuesses(answer, map);
    showMap(map);
    $("pano").hidden = true;
    const ms = answer.timings ? ` in ${Math.round(answer.timings.total_ms)} ms` : "";
    status([...notes, `Answered${ms}. Say more to narrow it down, or start over.`].join(" "));
    document.body.dataset.answered = String(state.turns.length);
  } catch (e) {
    if (epoch !== state.epoch) return;
    // 410: the building left the index; this conversation cannot go on (the message says so).
    if (e.status === 410) dropSession();
    status([...notes, e.message].join(" "), true);
  } finally {
    if (epoch === state.epoch) {
      setBusy(false);
      input.focus();
    }
  }
}

// Start over (or another building): the server forgets the session, the page its turns.
function restart() {
  if (state.session) forget(state.session);
  dropSession();
  state.turns = [];
  state.suggestions = [];
  state.order = null;
  state.epoch++;
  for (const id of ["turns", "room", "ask", "guesses", "map"]) $(id).replaceChildren();
  $("guesses-title").hidden = true;
  $("map-hint").hidden = false;
  $("pano").hidden = true;
  $("text").value = "";
  setBusy(false);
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
  // Leaving the page ends its session; coming back to it (the back button) starts a new one
  // with the turns shown, as after any session the server dropped.
  window.addEventListener("pagehide", () => {
    if (state.session) fetch(sessionPath(state.session), { method: "DELETE", keepalive: true });
  });
  try {
    await loadScans();
    document.body.dataset.ready = "1";
  } catch (e) {
    status(`Cannot list the scans: ${e.message}`, true);
  }
  $("text").focus();
});
