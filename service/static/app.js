// The dashboard: upload meshes, watch the jobs live (Server-Sent Events, polling as the
// fallback), and inspect a finished job in 3D. Plain ES modules, no build step.
import { Viewer } from './viewer.js';

const FINAL = new Set(['succeeded', 'failed', 'canceled']);
const POLL_MS = 1000;
const SSE_RETRY_MS = 5000;
const UPLOAD_CONCURRENCY = 3;
const KEY_STORAGE = 'autoragdoll.apiKey';
const $ = (sel) => document.querySelector(sel);

const state = { jobs: new Map(), selected: null, live: 'connecting', schema: null };
window.autoragdoll = state; // for the browser tests and curious users

// ------------------------------------------------------------------ HTTP

function headers() {
  const key = $('#api-key').value.trim();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

async function api(path, init = {}) {
  return fetch(path, { ...init, headers: { ...headers(), ...(init.headers || {}) } });
}

/** The problem+json document of a failed answer (or one made up from its status). */
async function problemOf(resp) {
  try {
    const doc = await resp.json();
    if (doc && doc.title) return doc;
  } catch { /* not JSON */ }
  return { title: `HTTP ${resp.status}`, detail: resp.statusText || 'request failed', status: resp.status };
}

function fetchArtifact(job, name) {
  const link = job.artifacts.find((a) => a.name === name);
  return api(link.href).then((r) => {
    if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
    return r;
  });
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === 'class') node.className = v;
    else if (k.startsWith('on')) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
}

// ------------------------------------------------------------------ options form

/** One form row per PipelineOptions property, typed from its JSON Schema. */
function buildOptionsForm(schema) {
  const form = $('#options');
  form.replaceChildren();
  for (const [name, prop] of Object.entries(schema.properties)) {
    const id = `opt-${name}`;
    const types = (prop.anyOf || [prop]).map((p) => p.type);
    const base = (prop.anyOf || [prop]).find((p) => p.type !== 'null') || prop;
    let input;
    if (base.enum) {
      input = el('select', { id, name });
      for (const v of base.enum) input.append(el('option', { value: v }, String(v)));
      input.value = prop.default;
    } else if (base.type === 'boolean') {
      input = el('input', { id, name, type: 'checkbox' });
      input.checked = Boolean(prop.default);
    } else if (base.type === 'integer' || base.type === 'number') {
      input = el('input', { id, name, type: 'number', step: base.type === 'integer' ? '1' : 'any' });
      for (const [k, attr] of [['minimum', 'min'], ['maximum', 'max']]) {
        if (base[k] !== undefined) input.setAttribute(attr, base[k]);
      }
      if (prop.default !== null && prop.default !== undefined) input.value = prop.default;
      else input.placeholder = 'automatic';
    } else {
      input = el('input', { id, name, type: 'text' });
      if (prop.default !== null && prop.default !== undefined) {
        input.value = typeof prop.default === 'string' ? prop.default : JSON.stringify(prop.default);
      } else input.placeholder = 'automatic';
    }
    input.dataset.kind = base.enum ? 'enum' : base.type || 'json';
    input.dataset.nullable = types.includes('null') ? '1' : '';
    form.append(el('label', { for: id, title: prop.description || '' }, prop.title || name), input);
    if (prop.description) form.append(el('div', { class: 'help' }, prop.description));
  }
  form.addEventListener('input', showChangedOptions);
  form.addEventListener('change', showChangedOptions);
}

function showChangedOptions() {
  const changed = Object.entries(formOptions()).map(([k, v]) => `${k}=${JSON.stringify(v)}`);
  $('#options-changed').textContent = changed.length ? `(${changed.join(', ')})` : '(defaults)';
}

/** The options that differ from the schema's defaults, as PipelineOptions JSON. */
function formOptions() {
  const out = {};
  for (const [name, prop] of Object.entries(state.schema?.properties || {})) {
    const input = document.getElementById(`opt-${name}`);
    let value;
    const kind = input.dataset.kind;
    if (kind === 'boolean') value = input.checked;
    else if (input.value.trim() === '') value = null;
    else if (kind === 'integer' || kind === 'number') value = Number(input.value);
    else if (kind === 'enum' || kind === 'string') value = input.value;
    else {
      try { value = JSON.parse(input.value); } catch { value = input.value; }
    }
    if (value === null && !input.dataset.nullable) continue;
    if (JSON.stringify(value) !== JSON.stringify(prop.default ?? null)) out[name] = value;
  }
  return out;
}

// ------------------------------------------------------------------ uploads

async function uploadAll(files) {
  const queue = [...files].map((file) => ({ file, row: uploadRow(file) }));
  const options = formOptions();
  const work = async () => {
    for (let item = queue.shift(); item; item = queue.shift()) await upload(item, options);
  };
  await Promise.all(Array.from({ length: UPLOAD_CONCURRENCY }, work));
}

function uploadRow(file) {
  const row = el('li', { class: 'pending' }, el('span', { class: 'name' }, file.name),
    el('span', { class: 'state' }, ' — uploading…'));
  $('#uploads').prepend(row);
  return row;
}

async function upload({ file, row }, options) {
  const body = new FormData();
  body.append('file', file, file.name);
  if (Object.keys(options).length) body.append('options', JSON.stringify(options));
  let resp;
  try {
    resp = await api('/v1/jobs', { method: 'POST', body });
  } catch (err) {
    showUploadProblem(row, { title: 'Network error', detail: String(err) });
    return;
  }
  if (!resp.ok) {
    showUploadProblem(row, await problemOf(resp));
    return;
  }
  const job = await resp.json();
  row.className = 'accepted';
  row.dataset.job = job.id;
  row.querySelector('.state').textContent = ' — queued';
  upsertJob(job);
}

function showUploadProblem(row, problem, status = 'refused') {
  row.className = 'error';
  row.querySelector('.state').textContent = ` — ${status}`;
  const extra = (problem.errors || []).map((e) => e.msg || JSON.stringify(e)).join('; ');
  row.append(el('span', { class: 'problem' }, el('b', {}, problem.title), ': ', problem.detail,
    extra ? ` (${extra})` : ''));
}

function setupDrop() {
  const zone = $('#drop');
  const stop = (e) => { e.preventDefault(); e.stopPropagation(); };
  for (const ev of ['dragenter', 'dragover']) zone.addEventListener(ev, (e) => { stop(e); zone.classList.add('over'); });
  for (const ev of ['dragleave', 'drop']) zone.addEventListener(ev, (e) => { stop(e); zone.classList.remove('over'); });
  zone.addEventListener('drop', (e) => uploadAll(e.dataTransfer.files));
  $('#files').addEventListener('change', (e) => { uploadAll(e.target.files); e.target.value = ''; });
}

// ------------------------------------------------------------------ jobs

function upsertJob(job) {
  const old = state.jobs.get(job.id);
  state.jobs.set(job.id, job);
  renderJobRow(job);
  for (const row of document.querySelectorAll(`#uploads li[data-job="${job.id}"]`)) {
    row.querySelector('.state').textContent = ` — ${job.status}`;
    if (job.error && !row.querySelector('.problem')) showUploadProblem(row, job.error, job.status);
  }
  if (state.selected === job.id && old?.status !== job.status) select(job.id);
}

function removeJob(id) {
  state.jobs.delete(id);
  document.getElementById(`job-${id}`)?.remove();
  if (state.selected === id) {
    state.selected = null;
    viewer.clear();
    showDetails(null);
  }
}

function renderJobRow(job) {
  const tbody = $('#jobs tbody');
  let tr = document.getElementById(`job-${job.id}`);
  const fresh = !tr;
  if (fresh) {
    tr = el('tr', { id: `job-${job.id}`, class: 'job', onclick: () => select(job.id) });
  }
  const unfinished = !FINAL.has(job.status);
  const button = el('button', {
    class: unfinished ? 'cancel' : 'delete',
    title: unfinished ? 'cancel the job' : 'delete the job and its files',
    onclick: (e) => { e.stopPropagation(); deleteJob(job.id); },
  }, unfinished ? 'cancel' : 'delete');
  const pct = Math.round(job.progress * 100);
  const bar = el('div', { class: 'bar', title: `${pct}%` }, el('div', { style: `width:${pct}%` }));
  const err = job.error ? el('div', { class: 'job-error' }, `${job.error.title}: ${job.error.detail}`) : null;
  tr.replaceChildren(
    el('td', { class: 'file', title: job.filename }, job.filename, err),
    el('td', {}, el('span', { class: `status ${job.status}` }, job.status)),
    el('td', {}, bar, el('div', { class: 'stage-name' }, job.stage && unfinished ? job.stage : '')),
    el('td', {}, button));
  tr.dataset.status = job.status;
  tr.classList.toggle('selected', state.selected === job.id);
  if (fresh) {
    // newest first (ids sort by creation time)
    const after = [...tbody.children].find((r) => r.id.slice(4) < job.id);
    tbody.insertBefore(tr, after || null);
  }
}

async function deleteJob(id) {
  const resp = await api(`/v1/jobs/${id}`, { method: 'DELETE' });
  if (resp.status === 204 || resp.status === 404) removeJob(id);
  else if (resp.ok) upsertJob(await resp.json());
  else alert((await problemOf(resp)).detail);
}

function needKey() {
  setLive('key');
  $('#api-key').classList.add('wanted');
  $('#api-key').focus();
}

async function refreshList() {
  const resp = await api('/v1/jobs?limit=100');
  if (resp.status === 401) { needKey(); return false; }
  if (!resp.ok) return false;
  const page = await resp.json();
  const ids = new Set(page.items.map((j) => j.id));
  for (const job of page.items) {
    const old = state.jobs.get(job.id);
    if (!old || JSON.stringify(old) !== JSON.stringify(job)) upsertJob(job);
  }
  for (const id of [...state.jobs.keys()]) if (!ids.has(id)) removeJob(id);
  return true;
}

function setLive(mode) {
  state.live = mode;
  const badge = $('#live');
  badge.className = `live ${mode}`;
  badge.textContent = { sse: 'live (events)', poll: 'polling', connecting: 'connecting…',
    key: 'this server needs an API key' }[mode];
}

/** Read a text/event-stream with fetch (so the API key header goes along). */
async function readEvents(path, onEvent, signal) {
  const resp = await api(path, { signal, headers: { Accept: 'text/event-stream' } });
  if (!resp.ok || !resp.body) throw new Error(`events: HTTP ${resp.status}`);
  setLive('sse');
  const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let cut;
    while ((cut = buffer.indexOf('\n\n')) >= 0) {
      const block = buffer.slice(0, cut);
      buffer = buffer.slice(cut + 2);
      let event = 'message';
      const data = [];
      for (const line of block.split('\n')) {
        if (line.startsWith('event:')) event = line.slice(6).trim();
        else if (line.startsWith('data:')) data.push(line.slice(5).trimStart());
      }
      if (data.length) onEvent(event, JSON.parse(data.join('\n')));
    }
  }
}

/** Live updates: the event stream while it works, polling while it does not. */
async function watchJobs() {
  const forcePoll = new URLSearchParams(location.search).has('poll');
  for (;;) {
    await refreshList().catch(() => false);
    if (!forcePoll) {
      try {
        await readEvents('/v1/events?limit=100', (event, data) => {
          if (event === 'job') upsertJob(data);
          else if (event === 'deleted') removeJob(data.id);
        });
        continue; // the server ended the stream: reconnect at once
      } catch { /* fall back to polling for a while */ }
    }
    if (state.live !== 'key') setLive('poll');
    const until = Date.now() + (forcePoll ? Infinity : SSE_RETRY_MS);
    while (Date.now() < until) {
      await new Promise((r) => setTimeout(r, POLL_MS));
      await refreshList().catch(() => false);
    }
  }
}

// ------------------------------------------------------------------ details and viewer

async function select(id) {
  state.selected = id;
  for (const tr of document.querySelectorAll('#jobs tr.job')) tr.classList.toggle('selected', tr.id === `job-${id}`);
  const job = state.jobs.get(id);
  showDetails(job);
  if (!job || job.status !== 'succeeded') {
    viewer.clear();
    $('#viewer-title').textContent = job ? `${job.filename}: ${job.status}` : 'Select a finished job';
    $('#viewer-status').textContent = job?.error ? `${job.error.title}: ${job.error.detail}` : '';
    return;
  }
  $('#viewer-title').textContent = job.filename;
  try {
    await viewer.load(job, fetchArtifact);
  } catch (err) {
    $('#viewer-status').textContent = `could not show the job: ${err}`;
  }
}

function showDetails(job) {
  const timings = $('#timings');
  const downloads = $('#downloads');
  const images = $('#debug-images');
  timings.replaceChildren();
  downloads.replaceChildren();
  images.replaceChildren();
  if (!job) return;
  const stages = job.timings?.stages || {};
  const longest = Math.max(...Object.values(stages), 1e-9);
  for (const [stage, seconds] of Object.entries(stages)) {
    timings.append(el('div', { class: 'tbar', 'data-stage': stage }, el('span', {}, stage),
      el('div', { class: 'fill', style: `width:${(100 * seconds) / longest}%` }),
      el('span', { class: 'num' }, `${(seconds * 1000).toFixed(0)} ms`)));
  }
  if (job.timings) timings.append(el('div', { class: 'tbar' }, el('b', {}, 'total'), el('span'),
    el('span', { class: 'num' }, `${job.timings.total.toFixed(2)} s`)));
  for (const a of job.artifacts) {
    const link = el('a', { href: a.href, download: a.name }, a.name);
    link.addEventListener('click', (e) => {
      if (!headers().Authorization) return; // a plain link works without a key
      e.preventDefault();
      fetchArtifact(job, a.name).then((r) => r.blob()).then((blob) => {
        const url = URL.createObjectURL(blob);
        el('a', { href: url, download: a.name }).click();
        setTimeout(() => URL.revokeObjectURL(url), 10000);
      });
    });
    downloads.append(el('li', {}, link, ` ${(a.size / 1024).toFixed(1)} KiB`));
  }
  for (const a of job.artifacts.filter((x) => x.name.startsWith('debug_'))) {
    const img = el('img', { alt: a.name });
    fetchArtifact(job, a.name).then((r) => r.blob()).then((b) => { img.src = URL.createObjectURL(b); });
    images.append(el('figure', {}, img, el('figcaption', {}, a.name.slice(6, -4).replace('_', ' '))));
  }
}

function setupViewerControls() {
  for (const box of document.querySelectorAll('#layers input[data-layer]')) {
    box.addEventListener('change', () => viewer.setLayer(box.dataset.layer, box.checked));
  }
  for (const radio of document.querySelectorAll('#layers input[name=anim]')) {
    radio.addEventListener('change', () => viewer.setAnimation(radio.value));
  }
}

// ------------------------------------------------------------------ start

const viewer = new Viewer($('#canvas'), $('#tooltip'), $('#viewer-status'));
state.viewer = viewer;

async function start() {
  const key = $('#api-key');
  key.value = localStorage.getItem(KEY_STORAGE) || '';
  key.addEventListener('change', () => {
    localStorage.setItem(KEY_STORAGE, key.value.trim());
    location.reload();
  });
  setupDrop();
  setupViewerControls();
  const resp = await api('/v1/schemas/pipeline-options');
  if (resp.ok) {
    state.schema = await resp.json();
    buildOptionsForm(state.schema);
    showChangedOptions();
  } else if (resp.status === 401) {
    needKey();
  }
  watchJobs();
  document.body.dataset.ready = '1';
}

start();
