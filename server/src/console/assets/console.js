// The surgnav operator's console: logs in, follows the server's overview (server-sent events),
// and sends the operator's actions. It decides nothing: every rule is the server's. Data is
// put in the page as text only (never as HTML).
'use strict';

const state = { csrf: null, overview: null, events: null, lastMessageMs: 0, connected: false };
// The server pushes at least every 0.5 s; silence for longer than this is a lost connection.
const SILENCE_MS = 1500;

const $ = (id) => document.getElementById(id);

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') node.className = v;
    else if (k.startsWith('on')) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

const mm = (v, digits = 2) => (v === undefined || v === null ? '—' : Number(v).toFixed(digits));
const vec = (v) => (v ? v.map((x) => Number(x).toFixed(2)).join(', ') : '—');
const time = (unixMs) => (unixMs ? new Date(unixMs).toLocaleTimeString() : '—');

// Puts `nodes` in `parent`, keeping each child that is already equal to its replacement, so a
// push that changes one row leaves the others (and a button under the operator's pointer) in
// place: a node replaced between press and release loses the click.
function sync(parent, nodes) {
  nodes.forEach((node, i) => {
    const old = parent.children[i];
    if (!old) parent.append(node);
    else if (!old.isEqualNode(node)) old.replaceWith(node);
  });
  while (parent.children.length > nodes.length) parent.lastElementChild.remove();
}

function fill(tableId, rows) {
  sync($(tableId).tBodies[0], rows);
}

async function call(method, path, body) {
  const headers = { 'content-type': 'application/json' };
  if (method !== 'GET' && state.csrf) headers['x-csrf-token'] = state.csrf;
  const response = await fetch(path, {
    method, headers, credentials: 'same-origin',
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  let data = null;
  try { data = await response.json(); } catch (_) { data = null; }
  if (response.status === 401) showLogin();
  if (!response.ok) throw new Error((data && data.error) || `${response.status} ${response.statusText}`);
  return data;
}

async function act(name, body) {
  $('action-error').textContent = '';
  try {
    return await call('POST', `/api/action/${name}`, body || {});
  } catch (e) {
    $('action-error').textContent = `${name.replaceAll('_', ' ')}: ${e.message}`;
    return null;
  }
}

function showLogin() {
  if (state.events) { state.events.close(); state.events = null; }
  view3dStop();
  $('view3d-on').checked = false;
  state.csrf = null;
  $('console').hidden = true;
  $('logout').hidden = true;
  $('operator').textContent = '';
  $('login-panel').hidden = false;
  setConnection('logged out', 'unknown');
}

function setConnection(text, cls) {
  const c = $('connection');
  c.textContent = text;
  c.className = `connection ${cls}`;
}

async function start() {
  try {
    const me = await call('GET', '/api/me');
    loggedIn(me);
  } catch (_) {
    showLogin();
  }
}

function loggedIn(me) {
  state.csrf = me.csrf;
  $('operator').textContent = me.operator;
  $('logout').hidden = false;
  $('login-panel').hidden = true;
  $('console').hidden = false;
  follow();
  refreshAudit();
}

function follow() {
  if (state.events) state.events.close();
  const events = new EventSource('/api/events');
  state.events = events;
  events.addEventListener('overview', (e) => {
    state.lastMessageMs = Date.now();
    if (!state.connected) { state.connected = true; setConnection('LIVE', 'live'); }
    const overview = JSON.parse(e.data);
    state.overview = overview;
    render(overview);
    document.body.dataset.serverUnixMs = String(overview.server_unix_ms);
  });
  events.addEventListener('error', () => {
    lost();
    // The browser retries by itself unless the server refused the stream (a lost login).
    if (events.readyState === EventSource.CLOSED) setTimeout(reconnect, 1000);
  });
}

async function reconnect() {
  try {
    await call('GET', '/api/me');
    follow();
  } catch (_) {
    setTimeout(reconnect, 1000);
  }
}

function lost() {
  if (state.connected || $('connection').classList.contains('unknown')) {
    state.connected = false;
    setConnection('CONNECTION TO THE SERVER LOST — reconnecting; what is shown is not live', 'lost');
    document.body.classList.add('stale');
  }
}

setInterval(() => {
  if (state.events && state.connected && Date.now() - state.lastMessageMs > SILENCE_MS) {
    lost();
    // A silent stream may be half-open: start a new one.
    follow();
  }
  if (state.connected) document.body.classList.remove('stale');
}, 250);

function options(select, values, keepFirst) {
  const current = select.value;
  const fixed = keepFirst ? [select.options[0]].filter(Boolean).map((o) => o.cloneNode(true)) : [];
  const wanted = values.join('\u0000');
  if (select.dataset.values === wanted) return;
  select.dataset.values = wanted;
  select.replaceChildren(...fixed, ...values.map((v) => el('option', { value: v }, v)));
  if ([...select.options].some((o) => o.value === current)) select.value = current;
}

function render(o) {
  $('application').textContent = o.application;
  renderAlarms(o.alarms);
  renderSession(o.session);
  renderHeadsets(o.headsets);
  fill('bodies', o.bodies.map((b) => el('tr', { class: `state-${b.state}`, 'data-body': `${b.device_id}/${b.body_id}` },
    el('td', {}, b.device_id), el('td', {}, b.body_id), el('td', {}, b.state),
    el('td', {}, b.age_s === null ? 'never' : mm(b.age_s, 1)), el('td', {}, mm(b.update_age_s, 1)),
    el('td', {}, mm(b.reprojection_rms_px)), el('td', {}, mm(b.position_sigma_mm)), el('td', {}, b.markers_used))));
  const s = o.session;
  options($('cal-tool'), s.tool_ids, false);
  options($('lm-tool'), s.tool_ids, true);
  options($('ver-tool'), s.tool_ids, true);
  options($('lm-landmark'), s.landmark_ids, false);
  options($('ver-landmark'), s.landmark_ids, false);
  const devices = o.headsets.map((h) => h.device_id);
  options($('cal-device'), devices, true);
  options($('lm-device'), devices, true);
  options($('ver-device'), devices, true);
  options($('dev-device'), devices, false);
  options($('cam-device'), devices, false);
  renderSteps(s.active);
  renderCalibrations(s.calibrations);
  renderLandmarks(s);
  renderRegistration(s);
  renderVerifications(s.verifications);
  renderDeviceSteps(o.headsets);
  renderRecording(o.recording);
}

// The live camera view: one frame at a time, asked for only while the box is ticked, at most
// CAMERA_HZ a second. An answer is the overlay's JSON length (4 bytes, little-endian), the
// overlay, then the pixels (JPEG or PNG as the headset sent them, or 8-bit grey).
const CAMERA_HZ = 4;
const camera = { running: false, overlay: null };

async function cameraLoop() {
  if (camera.running) return;
  camera.running = true;
  const canvas = $('cam-view');
  canvas.hidden = false;
  while ($('cam-on').checked && state.csrf) {
    const started = Date.now();
    const device = $('cam-device').value;
    try {
      const response = await fetch(`/api/camera/${encodeURIComponent(device)}`, { credentials: 'same-origin' });
      if (!response.ok) {
        let message = `${response.status}`;
        try { message = (await response.json()).error; } catch (_) { /* not JSON */ }
        $('cam-status').textContent = message;
      } else {
        const buffer = await response.arrayBuffer();
        const length = new DataView(buffer).getUint32(0, true);
        const overlay = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length)));
        await drawFrame(canvas, overlay, new Uint8Array(buffer, 4 + length));
        camera.overlay = overlay;
        canvas.dataset.sequence = String(overlay.sequence);
        canvas.dataset.device = overlay.device_id;
        $('cam-status').textContent = `${overlay.device_id} frame ${overlay.sequence}: ${overlay.markers.length} markers outlined, ${overlay.tips.length} tips`;
      }
    } catch (e) {
      $('cam-status').textContent = `camera view: ${e.message}`;
    }
    await new Promise((r) => setTimeout(r, Math.max(0, 1000 / CAMERA_HZ - (Date.now() - started))));
  }
  canvas.hidden = true;
  camera.running = false;
}

async function drawFrame(canvas, o, pixels) {
  if (canvas.width !== o.width_px || canvas.height !== o.height_px) { canvas.width = o.width_px; canvas.height = o.height_px; }
  const g = canvas.getContext('2d');
  if (o.encoding === 'gray8') {
    const image = g.createImageData(o.width_px, o.height_px);
    for (let i = 0; i < pixels.length; i += 1) {
      const v = pixels[i];
      image.data[4 * i] = v; image.data[4 * i + 1] = v; image.data[4 * i + 2] = v; image.data[4 * i + 3] = 255;
    }
    g.putImageData(image, 0, 0);
  } else {
    const bitmap = await createImageBitmap(new Blob([pixels], { type: `image/${o.encoding}` }));
    g.drawImage(bitmap, 0, 0);
    bitmap.close();
  }
  const line = (points, colour, width, close) => {
    g.strokeStyle = colour; g.lineWidth = width; g.beginPath();
    points.forEach(([u, v], i) => (i ? g.lineTo(u, v) : g.moveTo(u, v)));
    if (close) g.closePath();
    g.stroke();
  };
  g.font = 'bold 16px sans-serif';
  for (const m of o.markers) {
    line(m.corners_px, '#00e676', 2, true);
    const [u, v] = m.corners_px[0];
    g.fillStyle = '#00e676';
    g.fillText(`${m.id}`, u, v - 4);
  }
  for (const a of o.axes) {
    [[a.x_px, '#ff1744'], [a.y_px, '#00c853'], [a.z_px, '#2979ff']].forEach(([end, colour]) => { if (end) line([a.origin_px, end], colour, 3, false); });
    g.fillStyle = '#ffffff';
    g.fillText(a.body_id, a.origin_px[0] + 6, a.origin_px[1] + 18);
  }
  for (const t of o.tips) {
    g.strokeStyle = '#ffd600'; g.lineWidth = 3; g.beginPath();
    g.arc(t.tip_px[0], t.tip_px[1], 7, 0, 2 * Math.PI); g.stroke();
    g.fillStyle = '#ffd600';
    g.fillText(`${t.tool_id} tip`, t.tip_px[0] + 10, t.tip_px[1] - 8);
  }
}

// The coverage grid of a camera calibration: one cell per image region, filled where the
// board has been seen.
function coverageGrid(c) {
  const rows = [];
  for (let r = 0; r < c.grid_rows; r += 1) {
    rows.push(el('tr', {}, ...Array.from({ length: c.grid_cols }, (_, col) => {
      const covered = c.covered_cells[r * c.grid_cols + col];
      return el('td', { class: covered ? 'covered' : 'uncovered', 'data-cell': `${r},${col}`, title: covered ? 'covered' : 'not yet covered' });
    })));
  }
  return el('div', {},
    el('table', { class: 'coverage-grid', 'data-grid': `${c.grid_rows}x${c.grid_cols}` }, el('tbody', {}, rows)),
    el('span', { 'data-coverage': '' }, `${mm(100 * c.coverage, 0)} % of ${mm(100 * c.required_coverage, 0)} %`),
    c.views_refused ? el('div', { class: 'detail' }, `${c.views_refused} views refused${c.recent_refusals.length ? `: ${c.recent_refusals.join('; ')}` : ''}`) : null);
}

function renderDeviceSteps(headsets) {
  fill('device-steps', headsets.flatMap((h) => h.device_steps.map((d) => el('tr', { 'data-device-step': `${h.device_id}/${d.kind_id}`, 'data-phase': d.phase },
    el('td', {}, h.device_id), el('td', {}, d.kind), el('td', { class: `phase-${d.phase}` }, d.phase),
    el('td', { 'data-progress': '' }, `${d.collected} / ${d.required} ${d.counts}`),
    el('td', {}, d.elapsed_s === null ? '—' : `${mm(d.elapsed_s, 1)} / ${mm(d.duration_s, 1)}`),
    el('td', {}, d.coverage ? coverageGrid(d.coverage) : '—'),
    el('td', { 'data-missing-tilts': '' }, d.coverage ? (d.coverage.missing_tilts.join(', ') || 'none') : '—'),
    el('td', { class: 'detail' }, d.failure || d.result || '')))));
}

function renderRecording(r) {
  $('rec-start').disabled = !r || r.recording;
  $('rec-stop').disabled = !r || !r.recording;
  const facts = r ? [
    ['State', r.recording ? 'RECORDING' : 'not recording'], ['File', r.path || '—'],
    ['Frames', r.frames], ['Updates', r.updates], ['Dropped (records / frames)', `${r.records_dropped} / ${r.frames_dropped}`],
    ['Written (bytes)', r.bytes_written], ['Stopped', r.stopped || '—'],
  ] : [['State', 'this server has no recorder']];
  $('rec-facts').replaceChildren(...facts.flatMap(([k, v]) => [el('dt', {}, k), el('dd', { 'data-rec': k.split(' ')[0].toLowerCase() }, v)]));
}

function renderAlarms(alarms) {
  const box = $('alarms');
  sync(box, alarms.map((a) => el('div', { class: `alarm ${a.severity}`, 'data-alarm': a.key, role: 'alert' },
    el('strong', {}, a.severity === 'critical' ? 'ALARM ' : 'Warning '), a.text)));
  box.classList.toggle('has-critical', alarms.some((a) => a.severity === 'critical'));
}

function renderSession(s) {
  const reg = s.registration;
  const facts = [
    ['Session', s.session_id], ['Case', s.case_id || '(none started)'],
    ['In force', s.restored_not_in_force ? 'NO — restored, resume the case' : 'yes'],
    ['Saved', s.unsaved ? 'NO — unsaved changes' : 'yes'], ['File', s.file || '(no state directory)'],
    ['Registration', reg ? `${reg.registration.registration_id}, FRE ${mm(reg.registration.fre_mm)} mm, accepted ${time(reg.accepted_unix_ms)}` : 'none in force'],
  ];
  $('session-facts').replaceChildren(...facts.flatMap(([k, v]) => [el('dt', {}, k), el('dd', { 'data-fact': k.toLowerCase().replace(' ', '-') }, v)]));
}

function renderHeadsets(headsets) {
  fill('headsets', headsets.map((h) => el('tr', { 'data-device': h.device_id, class: h.connected ? '' : 'disconnected' },
    el('td', {}, h.device_id), el('td', {}, h.kind), el('td', {}, h.session_id), el('td', {}, h.connected ? 'connected' : 'DISCONNECTED'),
    el('td', {}, mm(h.frame_rate_hz, 1)), el('td', {}, `${mm(h.latency_p50_ms, 1)} / ${mm(h.latency_p99_ms, 1)}`),
    el('td', {}, h.frames_received), el('td', {}, h.frames_dropped), el('td', {}, h.frames_refused), el('td', {}, mm(h.round_trip_ms, 1)),
    el('td', {}, mm(h.capture_to_server_ms, 1)),
    el('td', {}, h.intrinsics.length ? h.intrinsics.map((c) => `cam ${c.camera_id}: f ${mm(c.fx_px, 1)}/${mm(c.fy_px, 1)} c ${mm(c.cx_px, 1)}/${mm(c.cy_px, 1)} (RMS ${mm(c.reprojection_rms_px)} px)`).join('; ') : 'announced'),
    el('td', {}, h.time_offset_ms === null ? 'none' : mm(h.time_offset_ms, 1)), el('td', {}, h.compensation_misses))));
}

function stepWhat(step) {
  if (step.kind === 'calibration') return `${step.method} calibration of ${step.tool_id}`;
  return `${step.kind} of ${step.landmark_id} with ${step.tool_id}`;
}

function stepResult(step) {
  if (step.failure) return step.failure;
  const c = step.calibration;
  if (c) return `tip ${vec(c.tip_offset_mm)} mm, residual ${mm(c.rms_residual_mm)} mm, spread ${mm(c.angular_spread_deg, 1)}°`;
  if (step.landmark) return `spread ${mm(step.landmark.spread_mm)} mm`;
  if (step.verification) return `${mm(step.verification.error_mm)} mm`;
  return '';
}

function renderSteps(steps) {
  fill('steps', steps.map((st) => el('tr', { 'data-step': st.step_id, 'data-phase': st.phase },
    el('td', {}, st.step_id), el('td', {}, stepWhat(st)), el('td', { class: `phase-${st.phase}` }, st.phase),
    el('td', {}, st.samples), el('td', {}, mm(st.rotation_range_deg, 1)), el('td', {}, `${mm(st.elapsed_s, 1)} / ${mm(st.duration_s, 1)}`),
    el('td', { 'data-result': st.step_id }, stepResult(st)),
    el('td', {},
      st.phase === 'pending' ? el('button', { onclick: () => act('accept_step', { step_id: st.step_id }), 'data-accept': st.step_id }, 'Accept') : null,
      st.phase === 'pending' ? el('button', { onclick: () => act('reject_step', { step_id: st.step_id }), 'data-reject': st.step_id }, 'Reject') : null,
      el('button', { onclick: () => act('cancel_step', { step_id: st.step_id }) }, 'Cancel')))));
}

function renderCalibrations(calibrations) {
  fill('calibrations', calibrations.map((c) => el('tr', { 'data-tool': c.tool_id },
    el('td', {}, c.tool_id), el('td', {}, c.method), el('td', { 'data-tip': c.tool_id }, vec(c.tip_offset_mm)),
    el('td', { 'data-residual': c.tool_id }, mm(c.rms_residual_mm, 3)), el('td', {}, mm(c.angular_spread_deg, 1)),
    el('td', {}, `${c.samples_used} / ${c.samples_rejected}`), el('td', {}, c.device_id))));
}

function residualsOf(s) {
  const reg = s.pending_registration || (s.registration && s.registration.registration);
  const byId = {};
  for (const p of (reg ? reg.points : [])) byId[p.landmark_id] = p;
  return { reg, byId };
}

function renderLandmarks(s) {
  const { byId } = residualsOf(s);
  fill('captures', s.landmarks.map((l) => {
    const p = byId[l.landmark_id];
    const stale = s.stale_landmarks.includes(l.landmark_id);
    return el('tr', { 'data-landmark': l.landmark_id, class: (p && p.outlier) || stale ? 'flagged' : '' },
      el('td', {}, l.landmark_id), el('td', {}, l.tool_id), el('td', {}, vec(l.tip_in_reference_mm)), el('td', {}, mm(l.spread_mm)),
      el('td', {}, l.samples), el('td', {}, p ? mm(p.residual_mm) : '—'), el('td', {}, p ? mm(p.leave_one_out_error_mm) : '—'),
      el('td', {}, stale ? 'STALE (tip recalibrated)' : p && p.outlier ? 'OUTLIER' : ''));
  }));
}

function renderRegistration(s) {
  const pending = s.pending_registration;
  const { reg } = residualsOf(s);
  $('reg-accept').disabled = !pending;
  $('reg-reject').disabled = !pending;
  const facts = reg ? [
    ['Registration', `${reg.registration_id} ${pending ? '(PENDING — accept or reject)' : '(in force)'}`],
    ['FRE (mm)', mm(reg.fre_mm, 3)], ['Expected FRE (mm)', mm(reg.expected_fre_mm, 3)],
    ['Estimated FLE (mm)', mm(reg.estimated_fle_mm, 3)], ['TRE model', reg.tre_model || 'Fitzpatrick–West–Maurer'],
    ['Reference body', reg.reference_body],
  ] : [['Registration', 'none computed']];
  $('reg-facts').replaceChildren(...facts.flatMap(([k, v]) => [el('dt', {}, k), el('dd', { 'data-fact': k }, v)]));
  const points = reg ? reg.points : [];
  fill('reg-points', points.map((p) => el('tr', { 'data-point': p.landmark_id, class: p.outlier ? 'flagged' : '' },
    el('td', {}, p.landmark_id), el('td', {}, mm(p.residual_mm, 3)), el('td', {}, mm(p.leave_one_out_error_mm, 3)), el('td', {}, p.outlier ? 'OUTLIER' : ''))));
  fill('reg-targets', (reg ? reg.targets : []).map((t) => el('tr', { 'data-target': t.target_id },
    el('td', {}, t.target_id), el('td', {}, mm(t.predicted_tre_mm, 3)), el('td', {}, mm(t.measured_error_mm, 3)))));
  plotResiduals(points);
}

function plotResiduals(points) {
  const canvas = $('reg-plot');
  const g = canvas.getContext('2d');
  g.clearRect(0, 0, canvas.width, canvas.height);
  if (!points.length) return;
  const top = Math.max(1, ...points.map((p) => Math.max(p.residual_mm, p.leave_one_out_error_mm || 0)));
  const left = 40, bottom = canvas.height - 40, height = bottom - 10;
  const w = (canvas.width - left - 10) / points.length;
  g.font = '11px sans-serif';
  g.fillStyle = '#333';
  g.fillText(`${top.toFixed(1)} mm`, 2, 14);
  g.fillText('0', 28, bottom);
  points.forEach((p, i) => {
    const x = left + i * w;
    const h = (p.residual_mm / top) * height;
    g.fillStyle = p.outlier ? '#c62828' : '#1565c0';
    g.fillRect(x + w * 0.15, bottom - h, w * 0.35, h);
    if (p.leave_one_out_error_mm !== null && p.leave_one_out_error_mm !== undefined) {
      const hl = (p.leave_one_out_error_mm / top) * height;
      g.fillStyle = '#9e9e9e';
      g.fillRect(x + w * 0.5, bottom - hl, w * 0.35, hl);
    }
    g.save();
    g.translate(x + w * 0.5, bottom + 4);
    g.rotate(Math.PI / 6);
    g.fillStyle = '#333';
    g.fillText(p.landmark_id, 0, 8);
    g.restore();
  });
  g.fillStyle = '#1565c0'; g.fillRect(canvas.width - 150, 4, 10, 10);
  g.fillStyle = '#333'; g.fillText('residual', canvas.width - 136, 13);
  g.fillStyle = '#9e9e9e'; g.fillRect(canvas.width - 80, 4, 10, 10);
  g.fillStyle = '#333'; g.fillText('leave-one-out', canvas.width - 66, 13);
}

function renderVerifications(verifications) {
  fill('verifications', verifications.map((v, i) => el('tr', { 'data-verification': i, class: v.within_tolerance ? 'pass' : 'flagged' },
    el('td', {}, v.tool_id), el('td', {}, v.landmark_id), el('td', { 'data-error': i }, mm(v.error_mm, 3)), el('td', {}, mm(v.tolerance_mm)),
    el('td', {}, v.within_tolerance ? 'PASS' : 'FLAGGED: recalibrate'), el('td', {}, v.device_id))));
}

async function refreshAudit() {
  try {
    const entries = await call('GET', '/api/audit');
    fill('audit-log', entries.slice().reverse().map((e) => el('tr', {},
      el('td', {}, e.seq), el('td', {}, time(e.unix_ms)), el('td', {}, e.actor), el('td', {}, e.action))));
  } catch (e) {
    $('action-error').textContent = `audit log: ${e.message}`;
  }
}

function formValues(form) {
  const values = {};
  for (const [k, v] of new FormData(form).entries()) if (v !== '') values[k] = v;
  return values;
}

function numbers(values, keys) {
  for (const k of keys) if (k in values) values[k] = Number(values[k]);
  return values;
}

document.addEventListener('DOMContentLoaded', () => {
  $('login-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    $('login-error').textContent = '';
    try {
      const me = await call('POST', '/login', { name: $('login-name').value, token: $('login-token').value });
      $('login-token').value = '';
      loggedIn(me);
    } catch (err) {
      $('login-error').textContent = err.message;
    }
  });
  $('logout').addEventListener('click', async () => {
    try { await call('POST', '/logout'); } catch (_) { /* logged out either way */ }
    showLogin();
  });
  $('calibration-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const v = numbers(formValues(e.target), ['duration_s']);
    v.review = $('cal-review').checked;
    act('start_calibration', v);
  });
  $('landmark-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    await act('capture_landmark', numbers(formValues(e.target), ['duration_s']));
    refreshAudit();
  });
  $('lm-undo').addEventListener('click', () => act('undo_landmark', {}));
  $('reg-compute').addEventListener('click', () => act('compute_registration', {}));
  const pendingId = () => state.overview && state.overview.session.pending_registration && state.overview.session.pending_registration.registration_id;
  $('reg-accept').addEventListener('click', async () => { await act('accept_registration', { registration_id: pendingId() }); refreshAudit(); });
  $('reg-reject').addEventListener('click', () => act('reject_registration', { registration_id: pendingId() }));
  $('nudge-form').addEventListener('submit', (e) => {
    e.preventDefault();
    act('nudge', numbers(formValues(e.target), ['distance_mm', 'angle_deg']));
  });
  $('verify-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    await act('verify_landmark', numbers(formValues(e.target), ['duration_s']));
    refreshAudit();
  });
  for (const button of document.querySelectorAll('[data-device]')) {
    button.addEventListener('click', () => {
      const v = numbers(formValues($('device-form')), ['duration_s']);
      const what = button.dataset.device;
      if (what === 'start') {
        const kind = v.kind;
        delete v.kind;
        act(`start_${kind}`, v);
      } else {
        delete v.duration_s;
        act(`${what}_device_step`, v);
      }
    });
  }
  for (const button of document.querySelectorAll('[data-case]')) {
    button.addEventListener('click', async () => {
      const v = formValues($('case-form'));
      const body = button.dataset.case === 'start_case' || button.dataset.case === 'resume_session' ? v : {};
      await act(button.dataset.case, body);
      refreshAudit();
    });
  }
  $('cam-on').addEventListener('change', () => { if ($('cam-on').checked) cameraLoop(); });
  $('rec-start').addEventListener('click', async () => { await act('start_recording', {}); refreshAudit(); });
  $('rec-stop').addEventListener('click', async () => { await act('stop_recording', {}); refreshAudit(); });
  $('audit-refresh').addEventListener('click', refreshAudit);
  start();
});

// --- The live 3D view ----------------------------------------------------------------------
// WebGL2, in the patient reference body's frame (mm). The server sends the models once
// (/api/scene/models, image space) and pushes the scene (/api/scene/events: every position
// already in the reference frame, computed by the server); the page only projects and draws.
// What it last drew is `window.surgnavView3d.drawn` (for the browser tests), pixels readable
// with `window.surgnavView3d.pixel(x, y)`.
const COLOURS = {
  planned: [255, 0, 255], captured: [0, 255, 255], tip: [255, 214, 0], headset: [255, 255, 255],
  x: [255, 23, 68], y: [0, 200, 83], z: [41, 121, 255], background: [38, 50, 56],
};
const POINT_SIZE_PX = 9;
const FRUSTUM_DEPTH_MM = 60;
const view3d = {
  gl: null, programs: null, models: null, meshes: [], scene: null, events: null, frame: 0,
  yaw: 0.6, pitch: 0.3, distance: 800, target: [0, 0, 0], fitted: false, drawn: null, pending: false,
};
window.surgnavView3d = view3d;

const VERTEX_SHADER = `#version 300 es
in vec3 position; in vec3 normal; in vec3 colour;
uniform mat4 viewProjection; uniform mat4 model; uniform float pointSize; uniform int lit;
uniform vec4 tint; uniform vec3 towardsEye;
out vec4 shade;
void main() {
  gl_Position = viewProjection * model * vec4(position, 1.0);
  gl_PointSize = pointSize;
  if (lit == 1) {
    vec3 n = normalize(mat3(model) * normal);
    shade = vec4(tint.rgb * (0.35 + 0.65 * abs(dot(n, towardsEye))), tint.a);
  } else {
    shade = vec4(colour, 1.0);
  }
}`;
const FRAGMENT_SHADER = `#version 300 es
precision highp float;
in vec4 shade; out vec4 colour;
void main() { colour = shade; }`;

// Column-major 4x4 matrices in Float64Array.
const m4 = {
  multiply(a, b) {
    const o = new Float64Array(16);
    for (let c = 0; c < 4; c += 1) for (let r = 0; r < 4; r += 1) {
      let s = 0;
      for (let k = 0; k < 4; k += 1) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  },
  perspective(fovY, aspect, near, far) {
    const f = 1 / Math.tan(fovY / 2);
    const o = new Float64Array(16);
    o[0] = f / aspect; o[5] = f; o[10] = (far + near) / (near - far); o[11] = -1; o[14] = (2 * far * near) / (near - far);
    return o;
  },
  lookAt(eye, target, up) {
    const z = norm(sub(eye, target));
    const x = norm(cross(up, z));
    const y = cross(z, x);
    return Float64Array.from([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
      -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
  },
  // A row-major 4x4 (the server's) as column-major.
  fromRowMajor(r) {
    const o = new Float64Array(16);
    for (let i = 0; i < 4; i += 1) for (let j = 0; j < 4; j += 1) o[j * 4 + i] = r[i * 4 + j];
    return o;
  },
  apply(m, p) {
    const v = [0, 1, 2, 3].map((r) => m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2] + m[12 + r]);
    return v;
  },
  identity: Float64Array.from([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]),
};
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => scale(a, 1 / (Math.hypot(a[0], a[1], a[2]) || 1));
const rgb = (hex) => [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));

function compile(gl) {
  const shader = (type, source) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, source);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  };
  const program = gl.createProgram();
  gl.attachShader(program, shader(gl.VERTEX_SHADER, VERTEX_SHADER));
  gl.attachShader(program, shader(gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
  gl.bindAttribLocation(program, 0, 'position');
  gl.bindAttribLocation(program, 1, 'normal');
  gl.bindAttribLocation(program, 2, 'colour');
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
  const u = (name) => gl.getUniformLocation(program, name);
  return {
    program, viewProjection: u('viewProjection'), model: u('model'), pointSize: u('pointSize'),
    lit: u('lit'), tint: u('tint'), towardsEye: u('towardsEye'),
  };
}

// One model's buffers, with per-vertex normals (the mean of its triangles').
function uploadMesh(gl, m) {
  const p = m.positions_mm;
  const normals = new Float32Array(p.length);
  const t = m.triangles;
  for (let i = 0; i < t.length; i += 3) {
    const [a, b, c] = [t[i], t[i + 1], t[i + 2]].map((k) => [p[3 * k], p[3 * k + 1], p[3 * k + 2]]);
    const n = cross(sub(b, a), sub(c, a));
    for (const k of [t[i], t[i + 1], t[i + 2]]) for (let j = 0; j < 3; j += 1) normals[3 * k + j] += n[j];
  }
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const buffer = (data, attribute) => {
    gl.bindBuffer(gl.ARRAY_BUFFER, gl.createBuffer());
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(attribute);
    gl.vertexAttribPointer(attribute, 3, gl.FLOAT, false, 0, 0);
  };
  buffer(new Float32Array(p), 0);
  buffer(normals, 1);
  gl.vertexAttrib3f(2, 1, 1, 1);
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, gl.createBuffer());
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, new Uint32Array(t), gl.STATIC_DRAW);
  gl.bindVertexArray(null);
  // Its centre and radius in image space, to frame it.
  let low = [Infinity, Infinity, Infinity], high = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < p.length; i += 3) for (let j = 0; j < 3; j += 1) { low[j] = Math.min(low[j], p[i + j]); high[j] = Math.max(high[j], p[i + j]); }
  return { ...m, vao, count: t.length, centre: scale(add(low, high), 0.5), radius: Math.hypot(...sub(high, low)) / 2 };
}

// Lines and points of `vertices` ([x, y, z, r, g, b] each, colours in 0..255), drawn unlit.
function drawUnlit(gl, prog, vertices, mode) {
  if (!vertices.length) return;
  const data = new Float32Array(vertices.length * 6);
  vertices.forEach((v, i) => { data.set([v[0], v[1], v[2], v[3] / 255, v[4] / 255, v[5] / 255], 6 * i); });
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const buffer = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
  gl.bufferData(gl.ARRAY_BUFFER, data, gl.STREAM_DRAW);
  gl.enableVertexAttribArray(0);
  gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 24, 0);
  gl.disableVertexAttribArray(1);
  gl.vertexAttrib3f(1, 0, 0, 1);
  gl.enableVertexAttribArray(2);
  gl.vertexAttribPointer(2, 3, gl.FLOAT, false, 24, 12);
  gl.uniform1i(prog.lit, 0);
  gl.uniformMatrix4fv(prog.model, false, new Float32Array(m4.identity));
  gl.drawArrays(mode, 0, vertices.length);
  gl.bindVertexArray(null);
  gl.deleteBuffer(buffer);
  gl.deleteVertexArray(vao);
}

// The reference frame's "up" and "front" for the default view: the image's superior (+z) and
// anterior (-y, LPS) once registered, else the reference marker's +y and +z.
function viewAxes(scene) {
  if (!scene.reference_from_image) return { up: [0, 1, 0], front: [0, 0, 1] };
  const r = scene.reference_from_image;
  return { up: norm([r[2], r[6], r[10]]), front: norm([-r[1], -r[5], -r[9]]) };
}

function fit(what) {
  const s = view3d.scene;
  if (!s) return;
  const placed = s.reference_from_image && view3d.meshes.length;
  // The reference's origin (its marker) belongs to everything, not to the model.
  const points = what === 'all' || !placed ? [[0, 0, 0]] : [];
  if (placed) {
    const m = m4.fromRowMajor(s.reference_from_image);
    for (const mesh of view3d.meshes.filter((x) => x.visible)) {
      const c = m4.apply(m, mesh.centre).slice(0, 3);
      for (const d of [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]) points.push(add(c, scale(d, mesh.radius)));
    }
  }
  if (what === 'all' || !placed) {
    for (const t of s.tools) points.push(t.tip_mm);
    for (const h of s.headsets) points.push(h.position_mm);
    for (const l of s.captured_landmarks) points.push(l.position_mm);
  }
  let low = [Infinity, Infinity, Infinity], high = [-Infinity, -Infinity, -Infinity];
  for (const p of points) for (let j = 0; j < 3; j += 1) { low[j] = Math.min(low[j], p[j]); high[j] = Math.max(high[j], p[j]); }
  view3d.target = scale(add(low, high), 0.5);
  const radius = Math.max(50, ...points.map((p) => Math.hypot(...sub(p, view3d.target))));
  view3d.distance = radius / Math.sin(Math.PI / 8) * 1.05;
  // From the front and a little to the side and above: depth reads better than face-on.
  view3d.yaw = 0.6;
  view3d.pitch = 0.3;
  view3d.fitted = true;
  requestDraw();
}

function eyeOf(scene) {
  const { up, front } = viewAxes(scene);
  const side = norm(cross(up, front));
  const around = add(scale(front, Math.cos(view3d.yaw)), scale(side, Math.sin(view3d.yaw)));
  const direction = add(scale(around, Math.cos(view3d.pitch)), scale(up, Math.sin(view3d.pitch)));
  return { eye: add(view3d.target, scale(direction, view3d.distance)), up };
}

function requestDraw() {
  if (view3d.pending) return;
  view3d.pending = true;
  requestAnimationFrame(() => { view3d.pending = false; draw3d(); });
}

function draw3d() {
  const { gl, programs: prog, scene: s } = view3d;
  if (!gl || !s) return;
  if (!view3d.fitted) fit('model');
  const canvas = gl.canvas;
  gl.viewport(0, 0, canvas.width, canvas.height);
  const [br, bg, bb] = COLOURS.background;
  gl.clearColor(br / 255, bg / 255, bb / 255, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  const { eye, up } = eyeOf(s);
  const view = m4.lookAt(eye, view3d.target, up);
  const projection = m4.perspective(Math.PI / 4, canvas.width / canvas.height, Math.max(1, view3d.distance / 100), view3d.distance * 10);
  const viewProjection = m4.multiply(projection, view);
  gl.useProgram(prog.program);
  gl.uniformMatrix4fv(prog.viewProjection, false, new Float32Array(viewProjection));
  gl.uniform1f(prog.pointSize, POINT_SIZE_PX);
  gl.uniform3fv(prog.towardsEye, new Float32Array(norm(sub(eye, view3d.target))));
  gl.enable(gl.DEPTH_TEST);
  // Models: opaque first, then the transparent ones blended, without writing depth.
  const drawnModels = [];
  if (s.reference_from_image) {
    const model = new Float32Array(m4.fromRowMajor(s.reference_from_image));
    const meshes = view3d.meshes.filter((m) => m.visible);
    for (const transparent of [false, true]) {
      for (const m of meshes.filter((x) => x.transparent === transparent)) {
        const [r, g, b] = rgb(m.colour);
        gl.uniformMatrix4fv(prog.model, false, model);
        gl.uniform1i(prog.lit, 1);
        gl.uniform4f(prog.tint, r / 255, g / 255, b / 255, transparent ? m.opacity : 1);
        if (transparent) { gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA); gl.depthMask(false); }
        gl.bindVertexArray(m.vao);
        gl.drawElements(gl.TRIANGLES, m.count, gl.UNSIGNED_INT, 0);
        gl.bindVertexArray(null);
        gl.disable(gl.BLEND); gl.depthMask(true);
        drawnModels.push({ name: m.name, triangles: m.count / 3, source_triangles: m.source_triangles });
      }
    }
  }
  // Lines: trajectories, the reference's axes, tool axes, headset frustums.
  const lines = [];
  const line = (a, b, c) => { lines.push([...a, ...c], [...b, ...c]); };
  for (const t of s.trajectories) line(t.entry_mm, t.target_mm, rgb(t.colour));
  const axis = s.reference_axis_length_mm;
  line([0, 0, 0], [axis, 0, 0], COLOURS.x);
  line([0, 0, 0], [0, axis, 0], COLOURS.y);
  line([0, 0, 0], [0, 0, axis], COLOURS.z);
  for (const t of s.tools) line(t.tip_mm, add(t.tip_mm, scale(t.handle_direction, s.tool_axis_length_mm)), COLOURS.tip);
  for (const h of s.headsets) {
    const right = cross(h.down, h.forward);
    const corner = (sx, sy) => add(add(h.position_mm, scale(h.forward, FRUSTUM_DEPTH_MM)), add(scale(right, sx * FRUSTUM_DEPTH_MM * 0.6), scale(h.down, sy * FRUSTUM_DEPTH_MM * 0.35)));
    const corners = [corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)];
    corners.forEach((c, i) => { line(h.position_mm, c, COLOURS.headset); line(c, corners[(i + 1) % 4], COLOURS.headset); });
    // The image's top edge, thicker in meaning: a second line just inside it.
    line(corner(-0.8, -0.8), corner(0.8, -0.8), COLOURS.headset);
  }
  drawUnlit(gl, prog, lines, gl.LINES);
  // Points on top of everything, in this order (a later one covers an earlier one).
  const points = [
    ...s.planned_landmarks.map((l) => ({ kind: 'planned', id: l.name, position_mm: l.position_mm, colour: COLOURS.planned })),
    ...s.captured_landmarks.map((l) => ({ kind: 'captured', id: l.landmark_id, position_mm: l.position_mm, colour: COLOURS.captured })),
    ...s.tools.map((t) => ({ kind: 'tip', id: t.tool_id, device_id: t.device_id, frame_sequence: t.frame_sequence, position_mm: t.tip_mm, colour: COLOURS.tip })),
    ...s.headsets.map((h) => ({ kind: 'headset', id: h.device_id, frame_sequence: h.frame_sequence, position_mm: h.position_mm, colour: COLOURS.headset })),
  ];
  gl.disable(gl.DEPTH_TEST);
  drawUnlit(gl, prog, points.map((p) => [...p.position_mm, ...p.colour]), gl.POINTS);
  // Where each point fell, px from the canvas's top left.
  const project = (p) => {
    const c = m4.apply(viewProjection, p);
    return c[3] > 0 ? [(c[0] / c[3] + 1) / 2 * canvas.width, (1 - c[1] / c[3]) / 2 * canvas.height] : null;
  };
  points.forEach((p, i) => { p.order = i; p.px = project(p.position_mm); });
  let modelCentrePx = null;
  if (s.reference_from_image && view3d.meshes.length) {
    const skin = view3d.meshes.find((m) => m.visible) || view3d.meshes[0];
    modelCentrePx = project(m4.apply(m4.fromRowMajor(s.reference_from_image), skin.centre).slice(0, 3));
  }
  view3d.frame += 1;
  view3d.drawn = { scene: s, points, models: drawnModels, model_centre_px: modelCentrePx, point_size_px: POINT_SIZE_PX, background: COLOURS.background, frame: view3d.frame };
  canvas.dataset.frames = String(view3d.frame);
  const placed = s.reference_from_image
    ? `models placed by registration ${s.registration_id}${s.registration_held ? ' (RESTORED, NOT IN FORCE)' : ''}`
    : 'models not placed: no registration';
  $('view3d-status').textContent = `${placed} · reference ${s.reference_body || 'none'} · ${s.planned_landmarks.length} planned, ${s.captured_landmarks.length} captured landmarks · ${s.tools.length} tool tips · ${s.headsets.length} headsets`;
}

// The pixel at (x, y) from the canvas's top left: [r, g, b, a].
view3d.pixel = (x, y) => {
  const gl = view3d.gl;
  const out = new Uint8Array(4);
  gl.readPixels(Math.round(x - 0.5), gl.canvas.height - 1 - Math.round(y - 0.5), 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, out);
  return [...out];
};

async function view3dStart() {
  const canvas = $('view3d');
  canvas.hidden = false;
  if (!view3d.gl) {
    const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
    if (!gl) { $('view3d-status').textContent = 'this browser has no WebGL2: the 3D view cannot be drawn'; return; }
    view3d.gl = gl;
    try {
      view3d.programs = compile(gl);
    } catch (e) {
      $('view3d-status').textContent = `3D view: ${e.message}`;
      view3d.gl = null;
      return;
    }
  }
  if (!view3d.models) {
    try {
      view3d.models = (await call('GET', '/api/scene/models')).models;
      view3d.meshes = view3d.models.map((m) => uploadMesh(view3d.gl, m));
    } catch (e) {
      $('view3d-status').textContent = `3D view: the models: ${e.message}`;
      view3d.models = null;
    }
  }
  if (!$('view3d-on').checked) { view3dStop(); return; }
  if (view3d.events) view3d.events.close();
  const events = new EventSource('/api/scene/events');
  view3d.events = events;
  events.addEventListener('scene', (e) => {
    view3d.scene = JSON.parse(e.data);
    requestDraw();
  });
  events.addEventListener('error', () => { $('view3d-status').textContent = '3D view: connection lost, reconnecting; what is shown is not live'; });
}

function view3dStop() {
  if (view3d.events) { view3d.events.close(); view3d.events = null; }
  $('view3d').hidden = true;
}

function view3dControls() {
  const canvas = $('view3d');
  let dragging = null;
  canvas.addEventListener('pointerdown', (e) => { dragging = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener('pointerup', () => { dragging = null; });
  canvas.addEventListener('pointermove', (e) => {
    if (!dragging) return;
    view3d.yaw -= (e.clientX - dragging[0]) * 0.01;
    view3d.pitch = Math.max(-1.5, Math.min(1.5, view3d.pitch + (e.clientY - dragging[1]) * 0.01));
    dragging = [e.clientX, e.clientY];
    requestDraw();
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    view3d.distance = Math.max(20, view3d.distance * Math.exp(e.deltaY * 0.001));
    requestDraw();
  }, { passive: false });
  $('view3d-on').addEventListener('change', () => { if ($('view3d-on').checked) view3dStart(); else view3dStop(); });
  $('view3d-fit-model').addEventListener('click', () => fit('model'));
  $('view3d-fit-all').addEventListener('click', () => fit('all'));
}
document.addEventListener('DOMContentLoaded', view3dControls);
