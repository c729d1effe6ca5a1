// The operator's console in Debian's headless Chromium, driven by playwright-core. Started by
// `tests/tests/console_browser.rs`, which runs the server and answers this script's requests on
// stdin (lines `@@<command> [argument]` on stdout, one answer line each):
//   @@stop / @@start   stop the console's listener, serve it again on the same address
//   @@restart          serve a new console (as a restarted server: only the state directory
//                      kept) on the same address
//   @@grpc-scene JSON  what the 3D view should draw for the drawn tools and headsets, from gRPC
//   @@bench-registration  a registration adopted and accepted (the benchmark's 3D view phase)
//   @@case <id>        start case <id> through the gRPC service; answers `ok <unix ms>`
//   @@grpc-compute     compute the registration through the gRPC service; answers its refusal
// Environment: CONSOLE_URL, OPERATOR_TOKEN, CERTIFICATE_DER_BASE64 (the server's certificate:
// the browser trusts it by its public key's SHA-256, nothing else), ARTEFACTS (screenshots),
// MODE (`test`; `procedure`, a procedure clicked through, each value compared with gRPC's;
// or `bench` for the page latency measurement, LATENCY_SAMPLES changes).
//   @@scene D hole|landmark NAME   headset D plays the catheter in hole NAME, or the pointer_50 on
//                                  landmark NAME, from its next frame; answers `ok <frames>`
//   @@grpc-session / @@grpc-recording / @@grpc-camera-calibration D   what gRPC reports, as JSON
import { chromium } from 'playwright-core';
import crypto from 'node:crypto';
import fs from 'node:fs';
import http from 'node:http';
import https from 'node:https';
import path from 'node:path';
import readline from 'node:readline';

const url = process.env.CONSOLE_URL;
const token = process.env.OPERATOR_TOKEN;
const artefacts = process.env.ARTEFACTS;
const mode = process.env.MODE || 'test';
const chromiumPath = process.env.CHROMIUM || '/usr/bin/chromium';
fs.mkdirSync(artefacts, { recursive: true });

const answers = readline.createInterface({ input: process.stdin });
const pending = [];
answers.on('line', (line) => { const next = pending.shift(); if (next) next(line); });
function ask(command) {
  return new Promise((resolve) => { pending.push(resolve); process.stdout.write(`@@${command}\n`); });
}

let checks = 0;
function check(condition, what) {
  if (!condition) throw new Error(`check failed: ${what}`);
  checks += 1;
  console.log(`ok - ${what}`);
}

const spki = crypto.createHash('sha256')
  .update(new crypto.X509Certificate(Buffer.from(process.env.CERTIFICATE_DER_BASE64, 'base64')).publicKey.export({ type: 'spki', format: 'der' }))
  .digest('base64');

// A request outside the browser (to forge what a browser would not), to the pinned server only.
const certificateDer = Buffer.from(process.env.CERTIFICATE_DER_BASE64, 'base64');
function raw(method, where, headers = {}, body = undefined) {
  return new Promise((resolve, reject) => {
    const request = https.request(new URL(where, url), { method, headers, rejectUnauthorized: false, agent: false }, (res) => {
      const peer = res.socket.getPeerCertificate();
      if (!peer || !peer.raw || !peer.raw.equals(certificateDer)) { reject(new Error('not the pinned certificate')); return; }
      let text = '';
      res.on('data', (d) => { text += d; });
      res.on('end', () => resolve({ status: res.statusCode, text }));
      // A stream of events never ends: its status is enough.
      if (String(res.headers['content-type']).startsWith('text/event-stream')) { res.destroy(); resolve({ status: res.statusCode, text: '' }); }
    });
    request.on('error', reject);
    if (body !== undefined) request.write(body);
    request.end();
  });
}

const browser = await chromium.launch({
  executablePath: chromiumPath,
  // Trust the server's own certificate, by its key's fingerprint: what the operator does once.
  // WebGL2 for the 3D view in software (SwiftShader), as a machine without a GPU draws it.
  args: [`--ignore-certificate-errors-spki-list=${spki}`, '--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
const context = await browser.newContext({ viewport: { width: 1400, height: 1000 } });
const page = await context.newPage();
const shot = (name) => page.screenshot({ path: path.join(artefacts, `${name}.png`), fullPage: true });

async function waitFor(predicate, timeoutMs, what) {
  const start = Date.now();
  for (;;) {
    if (await predicate()) return Date.now() - start;
    if (Date.now() - start > timeoutMs) throw new Error(`timed out after ${timeoutMs} ms waiting for ${what}`);
    await new Promise((r) => setTimeout(r, 20));
  }
}

async function logIn(name, secret) {
  await page.fill('#login-name', name);
  await page.fill('#login-token', secret);
  await page.click('#login-submit');
}

// --- The clicked-through procedure (MODE=procedure) ------------------------------------------
const A = 'hl2-a';
const B = 'hl2-b';
// The page shows lengths with 3 decimals (2 in the capture list): equal to within the rounding.
const SHOWN_3 = 0.0005 + 1e-9;
const SHOWN_2 = 0.005 + 1e-9;

async function grpc(command) { return JSON.parse(await ask(command)); }
async function play(device, what, name) {
  const answer = await ask(`scene ${device} ${what} ${name}`);
  if (!answer.startsWith('ok')) throw new Error(`scene ${what} ${name}: ${answer}`);
}
async function text(selector) { return ((await page.textContent(selector)) || '').trim(); }
// A number as the page shows it ('—' for none).
const shown = (t) => (t === '—' || t === '' ? null : Number(t));
const same = (page, grpcValue, tolerance) => (page === null || grpcValue === null ? page === grpcValue : Math.abs(page - grpcValue) <= tolerance);
async function refusedNothing(what) {
  const error = await text('#action-error');
  if (error) throw new Error(`${what}: the console says ${error}`);
}
async function tracked(device, body) {
  await page.waitForSelector(`#bodies tr.state-tracked[data-body="${device}/${body}"]`, { timeout: 60000 });
}

// Every value of the registration table, plot rows and targets equals gRPC's.
async function registrationMatches(reg, what) {
  check(same(shown(await text('#reg-facts dd[data-fact="FRE (mm)"]')), reg.fre_mm, SHOWN_3), `${what}: the FRE on the page is gRPC's (${reg.fre_mm})`);
  check(same(shown(await text('#reg-facts dd[data-fact="Expected FRE (mm)"]')), reg.expected_fre_mm, SHOWN_3), `${what}: the expected FRE is gRPC's`);
  check(same(shown(await text('#reg-facts dd[data-fact="Estimated FLE (mm)"]')), reg.estimated_fle_mm, SHOWN_3), `${what}: the estimated FLE is gRPC's`);
  check((await page.$$('#reg-points tbody tr')).length === reg.points.length, `${what}: one row per registered point (${reg.points.length})`);
  for (const p of reg.points) {
    const row = `#reg-points tr[data-point="${p.landmark_id}"]`;
    const residual = shown(await text(`${row} td:nth-child(2)`));
    const loo = shown(await text(`${row} td:nth-child(3)`));
    const outlier = (await text(`${row} td:nth-child(4)`)) === 'OUTLIER';
    check(same(residual, p.residual_mm, SHOWN_3) && same(loo, p.leave_one_out_error_mm, SHOWN_3) && outlier === p.outlier,
      `${what}: ${p.landmark_id} residual ${residual}, leave-one-out ${loo}, outlier ${outlier} as gRPC (${p.residual_mm}, ${p.leave_one_out_error_mm}, ${p.outlier})`);
    const listed = `#captures tr[data-landmark="${p.landmark_id}"]`;
    check(same(shown(await text(`${listed} td:nth-child(6)`)), p.residual_mm, SHOWN_2) && same(shown(await text(`${listed} td:nth-child(7)`)), p.leave_one_out_error_mm, SHOWN_2)
      && ((await text(`${listed} td:nth-child(8)`)) === 'OUTLIER') === p.outlier,
      `${what}: the capture list shows ${p.landmark_id}'s residual, leave-one-out error and flag`);
  }
  check((await page.$$('#reg-targets tbody tr')).length === reg.targets.length && reg.targets.length > 0, `${what}: one predicted-TRE row per target (${reg.targets.length})`);
  for (const t of reg.targets) {
    const row = `#reg-targets tr[data-target="${t.target_id}"]`;
    check(same(shown(await text(`${row} td:nth-child(2)`)), t.predicted_tre_mm, SHOWN_3) && same(shown(await text(`${row} td:nth-child(3)`)), t.measured_error_mm, SHOWN_3),
      `${what}: target ${t.target_id}: predicted TRE ${t.predicted_tre_mm}, measured ${t.measured_error_mm} as gRPC`);
  }
}

// Pixels of the residual plot in a colour: the bars of normal points (blue) and outliers (red).
async function plotted(rgb) {
  return page.evaluate((want) => {
    const c = document.getElementById('reg-plot');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] === want[0] && d[i + 1] === want[1] && d[i + 2] === want[2]) n += 1;
    return n;
  }, rgb);
}
const RED = [0xc6, 0x28, 0x28];
const BLUE = [0x15, 0x65, 0xc0];

async function capture(landmark, touched) {
  await play(A, 'landmark', touched);
  await tracked(A, 'pointer_50');
  await tracked(A, 'head_reference');
  await page.selectOption('#lm-landmark', landmark);
  const before = (await page.$$('#captures tbody tr')).length;
  await page.click('#lm-capture');
  await page.waitForFunction((n) => document.getElementById('action-error').textContent.length > 0
    || document.querySelectorAll('#captures tbody tr').length > n, before, { timeout: 60000 });
  await refusedNothing(`capture of ${landmark}`);
}

async function verify(landmark) {
  const before = (await page.$$('#verifications tbody tr')).length;
  await page.selectOption('#ver-landmark', landmark);
  await page.click('#ver-start');
  await page.waitForFunction((n) => document.getElementById('action-error').textContent.length > 0
    || document.querySelectorAll('#verifications tbody tr').length > n, before, { timeout: 60000 });
  await refusedNothing(`verification at ${landmark}`);
  return before;
}

async function procedure() {
  // 1. The catheter calibrated in the calibrator's 2 mm hole, seen by hl2-a.
  await play(A, 'hole', 'hole_2mm');
  await tracked(A, 'catheter');
  await tracked(A, 'calibrator');
  await page.selectOption('#cal-tool', 'catheter');
  await page.selectOption('#cal-method', 'calibrator');
  await page.fill('#cal-hole', 'hole_2mm');
  await page.fill('#cal-duration', '1.5');
  await page.selectOption('#cal-device', A);
  await page.check('#cal-review');
  await page.click('#cal-start');
  await refusedNothing('catheter calibration');
  await page.waitForSelector('#steps tr[data-phase="pending"], #steps tr[data-phase="failed"]', { timeout: 120000 });
  const failed = await page.$('#steps tr[data-phase="failed"]');
  if (failed) throw new Error(`the catheter calibration failed: ${await failed.textContent()}`);
  await shot('10-catheter-result');
  check((await text('#steps tr[data-phase="pending"]')).includes('residual'), 'the pending catheter calibration shows its tip and residual for review');
  await page.click('#steps tr[data-phase="pending"] button[data-accept]');
  await page.waitForSelector('#calibrations tr[data-tool="catheter"]');
  const tipShown = (await text('[data-tip="catheter"]')).split(',').map(Number);
  const residualShown = Number(await text('[data-residual="catheter"]'));
  const [x, y, z, rms] = (await ask('grpc-tip catheter')).split(' ').map(Number);
  check([x, y, z].every((v, i) => Math.abs(v - tipShown[i]) <= 0.005) && Math.abs(rms - residualShown) <= 0.0005,
    `the catheter's accepted tip and residual on the page are gRPC's (page ${tipShown} / ${residualShown}, gRPC ${x}, ${y}, ${z} / ${rms})`);

  // 2. Landmarks with the pointer_50 as hl2-a sees it; the last one touched at the wrong place.
  await page.selectOption('#lm-tool', 'pointer_50');
  await page.selectOption('#lm-device', A);
  // As the demo captures: about a second of the hand at rest.
  await page.fill('#lm-duration', '1');
  await page.fill('#ver-duration', '1');
  const good = ['nasion', 'vertex', 'inion', 'tragus_left', 'tragus_right'];
  for (const landmark of good) await capture(landmark, landmark);
  await capture('frontal_left', 'nasion');
  let g = await grpc('grpc-session');
  check(g.landmarks.length === 6 && (await page.$$('#captures tbody tr')).length === 6, 'six captures listed, as gRPC lists them');
  for (const l of g.landmarks) {
    const row = `#captures tr[data-landmark="${l.landmark_id}"]`;
    check(same(shown(await text(`${row} td:nth-child(4)`)), l.spread_mm, SHOWN_2) && Number(await text(`${row} td:nth-child(5)`)) === l.samples,
      `capture ${l.landmark_id}: spread ${l.spread_mm} mm over ${l.samples} samples, as gRPC`);
  }
  await shot('11-landmarks-captured');

  // 3. A registration with the mislabelled capture: computed, flagged, rejected, undone.
  await page.click('#reg-compute');
  await page.waitForSelector('#reg-points tr[data-point="frontal_left"]', { timeout: 30000 });
  await refusedNothing('compute registration');
  g = await grpc('grpc-session');
  check(g.pending && !g.registration, 'the computed registration is pending, not in force');
  await registrationMatches(g.pending, 'with the mislabelled capture');
  check(g.pending.points.find((p) => p.landmark_id === 'frontal_left').outlier, 'the landmark touched at the wrong place is an outlier');
  check(await page.isVisible('#captures tr.flagged[data-landmark="frontal_left"]'), 'the outlier is flagged in the capture list');
  check((await plotted(RED)) > 0 && (await plotted(BLUE)) > 0, 'the residual plot draws the outlier in red beside the others in blue');
  check(await page.isEnabled('#reg-accept') && await page.isEnabled('#reg-reject'), 'a pending registration can be accepted or rejected');
  await shot('12-registration-outlier');
  await page.click('#reg-reject');
  await page.waitForFunction(() => document.querySelector('#reg-facts dd[data-fact="Registration"]').textContent === 'none computed');
  g = await grpc('grpc-session');
  check(!g.pending && !g.registration, 'the rejected registration is gone, nothing in force (as gRPC says)');
  await page.click('#lm-undo');
  await page.waitForFunction(() => !document.querySelector('#captures tr[data-landmark="frontal_left"]'));
  g = await grpc('grpc-session');
  check(g.landmarks.length === 5 && !g.landmarks.some((l) => l.landmark_id === 'frontal_left'), 'undo removed the last capture (as gRPC lists them)');

  // 4. Captured again where it is; computed and accepted.
  await capture('frontal_left', 'frontal_left');
  await page.click('#reg-compute');
  await page.waitForFunction(() => document.querySelectorAll('#reg-points tbody tr').length === 6
    && document.querySelector('#reg-facts dd[data-fact="Registration"]').textContent.includes('PENDING'), null, { timeout: 30000 });
  await refusedNothing('compute registration');
  g = await grpc('grpc-session');
  await registrationMatches(g.pending, 'the registration');
  check(g.pending.points.every((p) => !p.outlier) && (await plotted(RED)) === 0, 'no outlier once the landmark is captured where it is');
  check(g.pending.fre_mm < 2, `the FRE is that of a good registration (${g.pending.fre_mm} mm)`);
  const id = g.pending.registration_id;
  await page.click('#reg-accept');
  await page.waitForFunction(() => !document.querySelector('#alarms [data-alarm="no_registration"]'));
  await page.waitForFunction((want) => (document.querySelector('[data-fact="registration"]') || {}).textContent.startsWith(want), id);
  g = await grpc('grpc-session');
  check(g.registration && g.registration.registration_id === id && !g.pending, `registration ${id} is in force, as gRPC says`);
  await registrationMatches(g.registration, 'in force');
  await shot('13-registration-accepted');

  // 5. Verification with the pointer on the nasion: there (pass), then claimed at the vertex (flag).
  await play(A, 'landmark', 'nasion');
  await tracked(A, 'pointer_50');
  // The live camera view of hl2-a: the markers outlined where the simulator drew them.
  await page.selectOption('#cam-device', A);
  await page.check('#cam-on');
  await page.waitForFunction(() => Number(document.getElementById('cam-view').dataset.sequence) > 0, null, { timeout: 30000 });
  const seen = await page.evaluate(async () => {
    const r = await fetch('/api/camera/hl2-a');
    const buffer = await r.arrayBuffer();
    const length = new DataView(buffer).getUint32(0, true);
    return { overlay: JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length))), pixels: buffer.byteLength - 4 - length };
  });
  const o = seen.overlay;
  check(o.device_id === A && o.encoding === 'gray8' && seen.pixels === o.width_px * o.height_px,
    `the camera view sends hl2-a's frame ${o.sequence} (${o.width_px}x${o.height_px} grey)`);
  const truth = JSON.parse(await ask(`truth ${A} ${o.sequence}`));
  check(Array.isArray(truth), `the rig knows frame ${o.sequence}`);
  const matched = o.markers.map((m) => {
    const t = truth.find((x) => x.id === m.id);
    return t ? Math.max(...m.corners_px.map(([u, v], i) => Math.hypot(u - t.corners_px[i][0], v - t.corners_px[i][1]))) : null;
  }).filter((d) => d !== null);
  // The outline is the pose estimate's projection: within a few pixels of the true corners.
  check(matched.length >= 2 && matched.every((d) => d <= 3), `the outlined markers lie on the true corners (${matched.map((d) => d.toFixed(2)).join(', ')} px off)`);
  check(o.tips.some((t) => t.tool_id === 'pointer_50') && o.axes.some((a) => a.body_id === 'head_reference'), 'the pointer\'s tip and the reference\'s axes are drawn');
  const green = await page.evaluate(() => {
    const c = document.getElementById('cam-view');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] === 0x00 && d[i + 1] === 0xe6 && d[i + 2] === 0x76) n += 1;
    return n;
  });
  check(green > 0, `the page draws the outlines over the frame (${green} px)`);
  await shot('17-camera-view');
  await page.uncheck('#cam-on');
  await page.waitForSelector('#cam-view', { state: 'hidden' });

  await page.selectOption('#ver-tool', 'pointer_50');
  await page.selectOption('#ver-device', A);
  const first = await verify('nasion');
  g = await grpc('grpc-session');
  let v = g.verifications[first];
  check(v.within_tolerance && (await text(`#verifications tr[data-verification="${first}"] td:nth-child(5)`)) === 'PASS'
    && same(shown(await text(`[data-error="${first}"]`)), v.error_mm, SHOWN_3), `verification at the nasion passes, ${v.error_mm} mm, as gRPC`);
  // The live 3D view, with the pointer on the nasion: what the page drew (in the reference
  // frame) is what gRPC reports, and the pixels at the drawn points are theirs.
  await page.check('#view3d-on');
  await page.waitForFunction(() => {
    const d = window.surgnavView3d.drawn;
    return d && d.models.length > 0 && d.scene.registration_id
      && d.scene.tools.some((t) => t.device_id === 'hl2-a' && t.tool_id === 'pointer_50')
      && d.scene.headsets.some((h) => h.device_id === 'hl2-a');
  }, null, { timeout: 30000 });
  await page.click('#view3d-fit-model');
  const frameBefore = await page.evaluate(() => window.surgnavView3d.frame);
  await page.waitForFunction((f) => window.surgnavView3d.frame > f + 2, frameBefore, { timeout: 10000 });
  check(true, 'the 3D view is drawn live (pushed scenes redrawn)');
  const seen3d = await page.evaluate(() => {
    const v = window.surgnavView3d;
    const d = v.drawn;
    const { gl } = v;
    const [w, h] = [gl.canvas.width, gl.canvas.height];
    const all = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, all);
    let painted = 0;
    for (let i = 0; i < all.length; i += 4) if (all[i] !== d.background[0] || all[i + 1] !== d.background[1] || all[i + 2] !== d.background[2]) painted += 1;
    const inside = (px) => px && px[0] >= 0 && px[1] >= 0 && px[0] < w && px[1] < h;
    return {
      scene: d.scene, models: d.models, painted, pixels: w * h, size: d.point_size_px,
      points: d.points.map((p) => ({ ...p, pixel: inside(p.px) ? v.pixel(p.px[0], p.px[1]) : null })),
      centre: inside(d.model_centre_px) ? v.pixel(d.model_centre_px[0], d.model_centre_px[1]) : null, background: d.background,
    };
  });
  await page.locator('#view3d').screenshot({ path: path.join(artefacts, '18-view3d.png') });
  console.log(`3D view: ${JSON.stringify(await page.evaluate(() => { const v = window.surgnavView3d; return { target: v.target, distance: v.distance, yaw: v.yaw, pitch: v.pitch, centre: v.drawn.model_centre_px, meshes: v.meshes.map((m) => [m.name, m.visible, m.centre, m.radius]), r: v.drawn.scene.reference_from_image, status: document.getElementById('view3d-status').textContent }; }))}`);
  const s3 = seen3d.scene;
  check(seen3d.models.some((m) => m.name === 'skin' && m.triangles > 1000) && seen3d.models.some((m) => m.name === 'ventricles'),
    `the 3D view draws the models (${seen3d.models.map((m) => `${m.name} ${m.triangles} triangles`).join(', ')})`);
  check(seen3d.centre && seen3d.centre.slice(0, 3).some((c, i) => c !== seen3d.background[i]) && seen3d.painted > 0.05 * seen3d.pixels,
    `the model covers the middle of the view (${seen3d.painted} of ${seen3d.pixels} px drawn)`);
  const expected3d = await grpc(`grpc-scene ${JSON.stringify({
    tools: s3.tools.map((t) => ({ device_id: t.device_id, tool_id: t.tool_id, frame_sequence: t.frame_sequence })),
    headsets: s3.headsets.map((h) => ({ device_id: h.device_id, frame_sequence: h.frame_sequence, camera_frame_sequence: h.camera_frame_sequence })),
  })}`);
  // The page's numbers are the server's f64 as JSON; gRPC's pass through another conversion
  // (a quaternion): equal to round-off.
  const MM_3D = 1e-6;
  const apart = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
  check(s3.registration_id === expected3d.registration_id && s3.reference_body === 'head_reference', `the 3D view is in ${s3.reference_body}'s frame, placed by registration ${s3.registration_id} (gRPC's)`);
  check(s3.planned_landmarks.length === expected3d.planned_landmarks.length && expected3d.planned_landmarks.every((e) => {
    const d = s3.planned_landmarks.find((l) => l.name === e.name);
    return d && apart(d.position_mm, e.position_mm) < MM_3D;
  }), `the ${s3.planned_landmarks.length} planned landmarks are drawn where gRPC's registration puts them`);
  check(s3.captured_landmarks.length === 6 && expected3d.captured_landmarks.every((e) => {
    const d = s3.captured_landmarks.find((l) => l.landmark_id === e.landmark_id);
    return d && apart(d.position_mm, e.position_mm) < MM_3D;
  }), 'the six captured landmarks are drawn where gRPC says they were captured');
  const tipA = expected3d.tools.find((t) => t.device_id === A && t.tool_id === 'pointer_50');
  const drawnTipA = s3.tools.find((t) => t.device_id === A && t.tool_id === 'pointer_50');
  check(tipA && tipA.expected && apart(drawnTipA.tip_mm, tipA.expected.tip_mm) < MM_3D && apart(drawnTipA.handle_direction, tipA.expected.handle_direction) < 1e-9,
    `hl2-a's pointer tip and axis in frame ${drawnTipA.frame_sequence} are gRPC's update's, in the reference frame (${drawnTipA.tip_mm.map((v) => v.toFixed(2))})`);
  check(expected3d.tools.every((t) => t.expected === null || apart(s3.tools.find((d) => d.device_id === t.device_id && d.tool_id === t.tool_id).tip_mm, t.expected.tip_mm) < MM_3D),
    `every tool tip drawn is gRPC's (${expected3d.tools.filter((t) => t.expected).length} of ${expected3d.tools.length} frames still streamed)`);
  const nasion = s3.planned_landmarks.find((l) => l.name === 'nasion');
  check(apart(drawnTipA.tip_mm, nasion.position_mm) < 5, `the pointer held on the nasion is drawn at the planned nasion (${apart(drawnTipA.tip_mm, nasion.position_mm).toFixed(2)} mm)`);
  const headA = expected3d.headsets.find((h) => h.device_id === A);
  const drawnHeadA = s3.headsets.find((h) => h.device_id === A);
  check(headA && headA.expected && apart(drawnHeadA.position_mm, headA.expected.position_mm) < MM_3D && apart(drawnHeadA.forward, headA.expected.forward) < 1e-9,
    `hl2-a's camera is drawn where its frame and gRPC's reference pose put it, ${Math.hypot(...drawnHeadA.position_mm).toFixed(0)} mm from the reference`);
  // Each point's pixel is its colour, unless a point drawn after it lies over it.
  const covered = (p) => seen3d.points.some((q) => q.order > p.order && q.px && Math.max(Math.abs(q.px[0] - p.px[0]), Math.abs(q.px[1] - p.px[1])) <= seen3d.size);
  const onScreen = seen3d.points.filter((p) => p.pixel);
  const exact = onScreen.filter((p) => p.colour.every((c, i) => c === p.pixel[i]));
  const wrong = onScreen.filter((p) => !exact.includes(p) && !covered(p));
  check(wrong.length === 0 && exact.length >= 8,
    `the pixels at the projected points are their colours (${exact.length} exact, ${onScreen.length - exact.length - wrong.length} under a later point, ${wrong.length} wrong${wrong.map((p) => ` ${p.kind} ${p.id} ${p.pixel}`).join(',')}; ${onScreen.length} on screen)`);
  const before3d = await page.evaluate(() => window.surgnavView3d.frame);
  await page.click('#view3d-fit-all');
  await page.waitForFunction((f) => window.surgnavView3d.frame > f, before3d);
  await page.locator('#view3d').screenshot({ path: path.join(artefacts, '19-view3d-all.png') });
  await page.uncheck('#view3d-on');
  await page.waitForSelector('#view3d', { state: 'hidden' });

  const second = await verify('vertex');
  g = await grpc('grpc-session');
  v = g.verifications[second];
  check(!v.within_tolerance && (await text(`#verifications tr[data-verification="${second}"] td:nth-child(5)`)).startsWith('FLAGGED')
    && same(shown(await text(`[data-error="${second}"]`)), v.error_mm, SHOWN_3), `the tip off the vertex is flagged, ${v.error_mm} mm, as gRPC`);
  await page.waitForSelector('#alarms .alarm.critical[data-alarm="verification_failed:pointer_50"]');
  check(true, 'a failed verification is a critical alarm at the top');
  await shot('14-verification-flagged');
  await verify('nasion');
  await page.waitForFunction(() => !document.querySelector('#alarms [data-alarm="verification_failed:pointer_50"]'));
  check(true, 'a newer passing verification clears the alarm');

  // 6. Recording, started and stopped with the buttons; what the page shows is gRPC's status.
  await page.waitForSelector('#rec-start:not([disabled])');
  await page.click('#rec-start');
  await page.waitForFunction(() => document.querySelector('#rec-facts dd[data-rec="state"]').textContent === 'RECORDING');
  await page.waitForFunction(() => Number(document.querySelector('#rec-facts dd[data-rec="frames"]').textContent) > 0, null, { timeout: 30000 });
  g = await grpc('grpc-recording');
  check(g.recording && g.path === (await text('#rec-facts dd[data-rec="file"]')), `the recording runs, to the file gRPC names (${g.path})`);
  await shot('15-recording');
  await page.click('#rec-stop');
  await page.waitForFunction(() => document.querySelector('#rec-facts dd[data-rec="state"]').textContent === 'not recording');
  g = await grpc('grpc-recording');
  const rec = async (key) => text(`#rec-facts dd[data-rec="${key}"]`);
  check(!g.recording && g.frames > 0 && Number(await rec('frames')) === g.frames && Number(await rec('updates')) === g.updates
    && Number(await rec('written')) === g.bytes_written && (await rec('stopped')) === g.stopped,
    `the stopped recording's frames, updates, bytes and reason on the page are gRPC's (${g.frames} frames, ${g.bytes_written} B, ${g.stopped})`);
  const again = await page.evaluate(async () => {
    const csrf = (await (await fetch('/api/me')).json()).csrf;
    const r = await fetch('/api/action/stop_recording', { method: 'POST', headers: { 'content-type': 'application/json', 'x-csrf-token': csrf }, body: '{}' });
    return { status: r.status, body: await r.text() };
  });
  check(again.status === 409 && again.body.includes('not recording'), `stopping a stopped recorder is refused with the reason (${again.status} ${again.body})`);
  await page.click('#audit-refresh');
  await page.waitForFunction(() => ['recording started', 'recording stopped'].every((what) => [...document.querySelectorAll('#audit-log tr')]
    .some((tr) => tr.children[2] && tr.children[2].textContent === 'operator alice (console)' && tr.children[3].textContent.startsWith(what))));
  check(true, 'starting and stopping the recording are in the audit log under the operator');

  // 7. A camera calibration of hl2-b: its coverage grid, missing tilts and progress are gRPC's.
  await page.selectOption('#dev-device', B);
  await page.selectOption('#dev-kind', 'camera_calibration');
  await page.fill('#device-form input[name="duration_s"]', '120');
  await page.click('[data-device="start"]');
  await refusedNothing('camera calibration');
  const stepRow = `#device-steps tr[data-device-step="${B}/camera_calibration"][data-phase="collecting"]`;
  await page.waitForSelector(stepRow);
  g = await grpc(`grpc-camera-calibration ${B}`);
  const grid = await page.$eval(`${stepRow} table.coverage-grid`, (t) => ({
    shape: t.dataset.grid, cells: t.querySelectorAll('td').length, covered: t.querySelectorAll('td.covered').length,
  }));
  check(grid.shape === `${g.grid_rows}x${g.grid_cols}` && grid.cells === g.grid_rows * g.grid_cols && grid.cells > 0
    && grid.covered === g.covered_cells.filter(Boolean).length,
    `the coverage grid is gRPC's: ${grid.shape}, ${grid.covered} of ${grid.cells} cells covered`);
  check((await text(`${stepRow} td[data-missing-tilts]`)) === (g.missing_tilts.join(', ') || 'none') && g.missing_tilts.length > 0,
    `the missing tilts are gRPC's (${g.missing_tilts.join(', ')})`);
  check((await text(`${stepRow} td[data-progress]`)) === `${g.views_accepted} / ${g.views_required} views`, `the progress is gRPC's (${g.views_accepted} / ${g.views_required} views)`);
  await shot('16-camera-calibration');
  await page.click('[data-device="cancel"]');
  await page.waitForSelector(`#device-steps tr[data-device-step="${B}/camera_calibration"][data-phase="cancelled"]`);
  check(true, 'the camera calibration is cancelled with its button');
}

try {
  // The page itself, with its policy.
  const response = await page.goto(url);
  check(response.ok(), 'the console page loads over HTTPS with the pinned certificate');
  const csp = response.headers()['content-security-policy'] || '';
  check(csp.includes("script-src 'self'") && csp.includes("frame-ancestors 'none'") && csp.includes("default-src 'none'"),
    `the page carries a content-security policy (${csp})`);
  await page.waitForSelector('#login-panel:not([hidden])');
  check(await page.isHidden('#console'), 'before login only the login form shows');

  if (mode === 'test') {
    // Nothing without a login, and nothing changes by GET.
    const anonymous = await raw('GET', '/api/overview');
    check(anonymous.status === 401, `the overview needs a login (${anonymous.status})`);
    const anonymousEvents = await raw('GET', '/api/events');
    check(anonymousEvents.status === 401, `the live updates need a login (${anonymousEvents.status})`);
    const anonymousAction = await raw('POST', '/api/action/start_case', { 'content-type': 'application/json' }, '{"case_id":"anon"}');
    check(anonymousAction.status === 401, `an action needs a login (${anonymousAction.status})`);
    const byGet = await raw('GET', '/api/action/start_case');
    check(byGet.status === 405, `no action is taken by GET (${byGet.status})`);

    await logIn('alice', 'not-the-operator-token');
    await page.waitForFunction(() => document.getElementById('login-error').textContent.length > 0);
    check((await page.textContent('#login-error')).includes('wrong operator token'), 'a wrong token is refused, with the reason');
    check((await context.cookies()).length === 0, 'a refused login sets no cookie');
    await shot('01-wrong-token');
  }

  await logIn('alice', token);
  await page.waitForSelector('#console:not([hidden])');
  await page.waitForSelector('#connection.live');
  check((await page.textContent('#operator')) === 'alice', 'the operator is logged in by name');

  const cookies = await context.cookies();
  const cookie = cookies.find((c) => c.name === '__Host-surgnav-console');
  check(cookie && cookie.httpOnly && cookie.secure && cookie.sameSite === 'Strict' && cookie.path === '/',
    `the login cookie is HttpOnly, Secure, SameSite=Strict, host-only (${JSON.stringify(cookie && { httpOnly: cookie.httpOnly, secure: cookie.secure, sameSite: cookie.sameSite })})`);
  check(!(await page.evaluate(() => document.cookie)).includes('surgnav'), "the page's scripts cannot read the login cookie");

  await page.waitForSelector('#headsets tr[data-device="hl2-a"]');
  await page.waitForSelector('#headsets tr[data-device="hl2-b"]');
  check((await page.textContent('#headsets tr[data-device="hl2-a"]')).includes('connected'), 'both simulated headsets show, connected');
  check(await page.isVisible('#alarms [data-alarm="no_registration"]'), 'the missing registration is an alarm at the top');
  await shot('02-overview');

  if (mode === 'test') {
    // State changes need the login's CSRF token and the console's own origin.
    const noCsrf = await page.evaluate(async () => {
      const r = await fetch('/api/action/start_case', { method: 'POST', headers: { 'content-type': 'application/json' }, body: '{"case_id":"forged"}' });
      return { status: r.status, body: await r.text() };
    });
    check(noCsrf.status === 403 && noCsrf.body.includes('missing CSRF token'), `a change without the CSRF token is refused (${noCsrf.status} ${noCsrf.body})`);
    const wrongCsrf = await page.evaluate(async () => {
      const r = await fetch('/api/action/start_case', { method: 'POST', headers: { 'content-type': 'application/json', 'x-csrf-token': 'f'.repeat(64) }, body: '{"case_id":"forged"}' });
      return { status: r.status, body: await r.text() };
    });
    check(wrongCsrf.status === 403 && wrongCsrf.body.includes('wrong CSRF token'), `a change with another CSRF token is refused (${wrongCsrf.status})`);
    const csrf = await page.evaluate(async () => (await (await fetch('/api/me')).json()).csrf);
    const login = (await context.cookies()).find((c) => c.name === '__Host-surgnav-console');
    const foreign = await raw('POST', '/api/action/start_case', {
      origin: 'https://evil.example', 'x-csrf-token': csrf, cookie: `${login.name}=${login.value}`, 'content-type': 'application/json',
    }, '{"case_id":"forged"}');
    check(foreign.status === 403 && foreign.text.includes('cross-site'), `a change from another origin is refused even with the login and its token (${foreign.status} ${foreign.text})`);
    const withBoth = await raw('POST', '/api/action/start_case', {
      'x-csrf-token': csrf, cookie: `${login.name}=${login.value}`, 'content-type': 'application/json',
    }, '{"case_id":');
    check(withBoth.status === 400 && withBoth.text.includes('request body'), `a malformed action body is refused with the reason (${withBoth.status} ${withBoth.text})`);

    // A real cross-site page that posts a form at the console.
    const evil = http.createServer((_, res) => {
      res.setHeader('content-type', 'text/html');
      res.end(`<form id="f" method="POST" action="${url}api/action/start_case" enctype="text/plain"><input name='{"case_id":"forged","x":"' value='"}'></form><script>document.getElementById('f').submit()</script>`);
    });
    await new Promise((r) => evil.listen(0, '127.0.0.1', r));
    const attacker = await context.newPage();
    const [forged] = await Promise.all([
      attacker.waitForResponse((r) => r.url().startsWith(`${url}api/action/`)),
      attacker.goto(`http://127.0.0.1:${evil.address().port}/`),
    ]);
    check([401, 403].includes(forged.status()), `a cross-site form post is refused (${forged.status()} ${await forged.text()})`);
    await attacker.close();
    evil.close();
    const after = await page.evaluate(async () => (await (await fetch('/api/overview')).json()).session.case_id);
    check(after === null, `no refused request changed the session (case ${after})`);

    // An action through the console, audited under the operator's name.
    await page.fill('#case-id', 'case-42');
    await page.click('[data-case="start_case"]');
    await page.waitForFunction(() => (document.querySelector('[data-fact="case"]') || {}).textContent === 'case-42');
    await page.waitForFunction(() => [...document.querySelectorAll('#audit-log td')].some((td) => td.textContent === 'operator alice (console)'));
    check(true, 'a case started at the console shows on the page and in the audit log under the operator');

    // A refusal reads the same on the page as through the gRPC service.
    await page.click('#reg-compute');
    await page.waitForFunction(() => document.getElementById('action-error').textContent.length > 0);
    const shown = await page.textContent('#action-error');
    const grpc = await ask('grpc-compute');
    check(shown === `compute registration: ${grpc}`, `a refused registration reads as the gRPC refusal ("${shown}" vs "${grpc}")`);
    await shot('03-case-and-refusal');

    // Pivot calibration of the pointer, clicked through, while hl2-a watches it pivot.
    await page.waitForSelector('#bodies tr.state-tracked[data-body="hl2-a/pointer_80"]', { timeout: 60000 });
    check(true, 'the pivoting pointer shows tracked by hl2-a');
    await page.selectOption('#cal-tool', 'pointer_80');
    await page.selectOption('#cal-method', 'pivot');
    await page.fill('#cal-duration', '4');
    await page.selectOption('#cal-device', 'hl2-a');
    await page.check('#cal-review');
    await page.click('#cal-start');
    await page.waitForSelector('#steps tr[data-phase="collecting"]', { timeout: 30000 });
    await page.waitForFunction(() => Number((document.querySelector('#steps tr[data-phase="collecting"] td:nth-child(4)') || {}).textContent) > 0, null, { timeout: 60000 });
    await shot('06-pivot-collecting');
    await page.waitForSelector('#steps tr[data-phase="pending"], #steps tr[data-phase="failed"]', { timeout: 240000 });
    const failed = await page.$('#steps tr[data-phase="failed"]');
    if (failed) throw new Error(`the pivot calibration failed: ${await failed.textContent()}`);
    await shot('07-pivot-result');
    check((await page.textContent('#steps tr[data-phase="pending"]')).includes('residual'), 'the pending pivot result shows its tip and residual for review');
    await page.click('#steps tr[data-phase="pending"] button[data-accept]');
    await page.waitForSelector('#calibrations tr[data-tool="pointer_80"]');
    const tipShown = (await page.textContent('[data-tip="pointer_80"]')).split(',').map(Number);
    const residualShown = Number(await page.textContent('[data-residual="pointer_80"]'));
    const [x, y, z, rms] = (await ask('grpc-tip pointer_80')).split(' ').map(Number);
    const same = [x, y, z].every((v, i) => Math.abs(v - tipShown[i]) <= 0.005) && Math.abs(rms - residualShown) <= 0.0005;
    check(same, `the accepted tip and residual on the page are the gRPC API's (page ${tipShown} / ${residualShown}, gRPC ${x}, ${y}, ${z} / ${rms})`);
    await shot('08-pivot-accepted');

    // The server goes away: the page says so within 2 s. It comes back as a new console on the
    // same state directory and address (nothing kept in memory): the page recovers by itself,
    // with the login it had (no new login) and its CSRF token still good for a change.
    const before = Number(await page.evaluate(() => document.body.dataset.serverUnixMs));
    const cookieBefore = (await context.cookies()).find((c) => c.name === '__Host-surgnav-console').value;
    await ask('stop');
    const shownAfterMs = await waitFor(() => page.isVisible('#connection.lost'), 2000, 'the lost connection to show');
    check(shownAfterMs <= 2000, `a stopped server shows on the page within 2 s (${shownAfterMs} ms after the stop)`);
    await shot('04-server-stopped');
    await ask('restart');
    await page.waitForSelector('#connection.live', { timeout: 15000 });
    await page.waitForFunction((b) => Number(document.body.dataset.serverUnixMs) > b + 1000, before, { timeout: 15000 });
    check(await page.isHidden('#connection.lost'), 'the page recovers by itself when the restarted server returns');
    check(await page.isHidden('#login-panel') && await page.isVisible('#console') && (await page.textContent('#operator')) === 'alice',
      'the restarted server knows the login: no new login asked for');
    const cookieAfter = (await context.cookies()).find((c) => c.name === '__Host-surgnav-console').value;
    check(cookieAfter === cookieBefore, 'the page goes on with the cookie it had');
    await shot('05-recovered');
    const caseAfter = await page.textContent('[data-fact="case"]');
    check(caseAfter === 'case-42', 'after recovery the page shows the live session again');
    await page.fill('#case-id', 'case-43');
    await page.click('[data-case="start_case"]');
    await page.waitForFunction(() => (document.querySelector('[data-fact="case"]') || {}).textContent === 'case-43', null, { timeout: 10000 });
    check((await text('#action-error')) === '', 'after the restart a change made at the page (its CSRF token) is taken');
    await page.click('#audit-refresh');
    await page.waitForFunction(() => [...document.querySelectorAll('#audit-log tr')]
      .some((tr) => tr.children[2] && tr.children[2].textContent === 'operator alice (console)' && tr.children[3].textContent.includes('case-43')));
    check(true, 'the change after the restart is audited under the operator who logged in before it');
  } else if (mode === 'procedure') {
    await procedure();
  } else {
    // From a state change made through the gRPC service to the page showing it.
    const samples = Number(process.env.LATENCY_SAMPLES || 50);
    const latencies = [];
    for (let i = 0; i < samples; i += 1) {
      const id = `bench-${i}`;
      const seen = page.evaluate((want) => new Promise((resolve) => {
        const probe = () => (document.querySelector('[data-fact="case"]') || {}).textContent === want;
        if (probe()) { resolve(Date.now()); return; }
        const observer = new MutationObserver(() => { if (probe()) { observer.disconnect(); resolve(performance.timeOrigin + performance.now()); } });
        observer.observe(document.body, { subtree: true, childList: true, characterData: true });
      }), id);
      const answer = await ask(`case ${id}`);
      const changedMs = Number(answer.split(' ')[1]);
      latencies.push((await seen) - changedMs);
    }
    latencies.sort((a, b) => a - b);
    const q = (p) => latencies[Math.min(latencies.length - 1, Math.floor(p * latencies.length))];
    console.log(`console-latency: samples ${latencies.length} p50_ms ${q(0.5).toFixed(1)} p99_ms ${q(0.99).toFixed(1)} max_ms ${latencies[latencies.length - 1].toFixed(1)}`);
    // The pipeline with the page open and the live camera view closed, then open, as long each.
    const cameraS = Number(process.env.CAMERA_S || 0);
    if (cameraS > 0) {
      await ask('mark view-closed');
      await new Promise((r) => setTimeout(r, cameraS * 1000));
      await page.selectOption('#cam-device', 'hl2-a');
      await ask('mark view-open');
      await page.check('#cam-on');
      const shown = new Set();
      const until = Date.now() + cameraS * 1000;
      while (Date.now() < until) {
        shown.add(await page.evaluate(() => document.getElementById('cam-view').dataset.sequence));
        await new Promise((r) => setTimeout(r, 50));
      }
      await ask('mark view-done');
      await page.uncheck('#cam-on');
      console.log(`camera-view: frames_shown ${[...shown].filter(Boolean).length} seconds ${cameraS}`);
    }
    // Then the 3D view closed and open, as long each, with a registration in force so that the
    // models are drawn.
    const view3dS = Number(process.env.VIEW3D_S || 0);
    if (view3dS > 0) {
      const registered = await ask('bench-registration');
      if (!registered.startsWith('ok')) throw new Error(`the benchmark's registration: ${registered}`);
      await ask('mark view3d-closed');
      await new Promise((r) => setTimeout(r, view3dS * 1000));
      await ask('mark view3d-open');
      await page.check('#view3d-on');
      await page.waitForFunction(() => window.surgnavView3d.drawn && window.surgnavView3d.drawn.models.length > 0, null, { timeout: 30000 });
      const first = await page.evaluate(() => window.surgnavView3d.frame);
      const from = Date.now();
      await new Promise((r) => setTimeout(r, view3dS * 1000));
      const drawn = await page.evaluate(() => ({ frame: window.surgnavView3d.frame, triangles: window.surgnavView3d.drawn.models.reduce((n, m) => n + m.triangles, 0) }));
      const seconds = (Date.now() - from) / 1000;
      await ask('mark view3d-done');
      await page.uncheck('#view3d-on');
      console.log(`view3d: frames_drawn ${drawn.frame - first} seconds ${seconds.toFixed(1)} triangles ${drawn.triangles}`);
    }
  }
  console.log(`console-test: ${checks} checks passed`);
  await browser.close();
  process.exit(0);
} catch (e) {
  console.error(`console-test FAILED: ${e.stack || e}`);
  try { await shot('failure'); } catch (_) { /* the page may be gone */ }
  await browser.close();
  process.exit(1);
}
