// The operator's console in Debian's headless Chromium, driven by playwright-core. Started by
// `tests/tests/console_browser.rs`, which runs the server and answers this script's requests on
// stdin (lines `@@<command> [argument]` on stdout, one answer line each):
//   @@stop / @@start   stop the console's listener, serve it again on the same address
//   @@case <id>        start case <id> through the gRPC service; answers `ok <unix ms>`
//   @@grpc-compute     compute the registration through the gRPC service; answers its refusal
// Environment: CONSOLE_URL, OPERATOR_TOKEN, CERTIFICATE_DER_BASE64 (the server's certificate:
// the browser trusts it by its public key's SHA-256, nothing else), ARTEFACTS (screenshots),
// MODE (`test`, or `bench` for the page latency measurement, LATENCY_SAMPLES changes).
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
  args: [`--ignore-certificate-errors-spki-list=${spki}`, '--no-sandbox'],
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

    // The server goes away: the page says so within 2 s; it recovers when the server returns.
    const before = Number(await page.evaluate(() => document.body.dataset.serverUnixMs));
    await ask('stop');
    const shownAfterMs = await waitFor(() => page.isVisible('#connection.lost'), 2000, 'the lost connection to show');
    check(shownAfterMs <= 2000, `a stopped server shows on the page within 2 s (${shownAfterMs} ms after the stop)`);
    await shot('04-server-stopped');
    await ask('start');
    await page.waitForSelector('#connection.live', { timeout: 15000 });
    await page.waitForFunction((b) => Number(document.body.dataset.serverUnixMs) > b + 1000, before, { timeout: 15000 });
    check(await page.isHidden('#connection.lost'), 'the page recovers by itself when the server returns');
    await shot('05-recovered');
    const caseAfter = await page.textContent('[data-fact="case"]');
    check(caseAfter === 'case-42', 'after recovery the page shows the live session again');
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
