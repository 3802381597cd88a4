// The status overlay: connection state, speaking mode, latency and underruns (from `stats`), the
// avatar in use, and the last problem seen (malformed message, unknown bone, lost server), which also
// goes to the console, or a note (the end of a run). Text only; the page keeps running whatever is
// shown here.

const $ = (id) => document.getElementById(id);

export class Overlay {
  constructor() {
    this.warnings = [];          // [{text, count}], newest last
    this.stateEl = $('state');
    this.modeEl = $('mode');
    this.latencyEl = $('latency');
    this.underrunsEl = $('underruns');
    this.avatarEl = $('avatar');
    this.warningEl = $('warning');
    this.lineText = null;        // the warning or note on the last line, without ⚠ and count
  }

  setState(state) {
    this.stateEl.textContent = state;
    this.stateEl.className = state;
  }

  setMode(mode) {
    this.modeEl.textContent = mode || '–';
  }

  setStats(stats) {
    const l = stats.latency_ms;
    const p95 = Number.isFinite(l.p95) ? ` · p95 ${Math.round(l.p95)} ms` : '';
    this.latencyEl.textContent = `${Math.round(l.p50)} ms${p95}`;
    this.underrunsEl.textContent = Number.isFinite(stats.underruns) ? String(stats.underruns) : '–';
    if (stats.mode) this.setMode(stats.mode);
  }

  setAvatar(text) {
    this.avatarEl.textContent = text;
  }

  warn(text, detail) {
    const last = this.warnings.find((w) => w.text === text);
    if (last) {
      last.count += 1;
    } else {
      this.warnings.push({ text, count: 1 });
      if (this.warnings.length > 20) this.warnings.shift();
      console.warn(`bodyformer viewer: ${text}`, detail === undefined ? '' : detail);
    }
    const w = last || this.warnings[this.warnings.length - 1];
    this._line(text, `⚠ ${w.text}${w.count > 1 ? ` (×${w.count})` : ''}`);
  }

  // News rather than a problem: shown on the same line, without ⚠ or a count.
  note(text) {
    if (this.lineText !== text) console.info(`bodyformer viewer: ${text}`);
    this._line(text, text);
  }

  // Empty the last line if it shows one of these texts (a lost connection that is back).
  clear(...texts) {
    if (texts.includes(this.lineText)) this._line(null, '');
  }

  _line(text, shown) {
    this.lineText = text;
    this.warningEl.textContent = shown;
  }
}
