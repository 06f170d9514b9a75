// Server-sent events over fetch (an EventSource cannot send the Authorization header): parses the
// text/event-stream and reconnects after a dropped connection (the server's first event then tells the
// current state, so nothing is missed for good).

const RETRY_MIN_MS = 500;
const RETRY_MAX_MS = 10000;

export class EventStream {
  /**
   * ``onEvent(type, data, id)`` for each event (data parsed as JSON); ``onState(text)`` with "connecting",
   * "live", "reconnecting (...)" or "closed (...)".
   */
  constructor(url, headers, onEvent, onState) {
    this.url = url;
    this.headers = headers;
    this.onEvent = onEvent;
    this.onState = onState;
    this.abort = new AbortController();
    this.closed = false;
    this.run();
  }

  close() {
    this.closed = true;
    this.abort.abort();
  }

  async run() {
    let delay = RETRY_MIN_MS;
    while (!this.closed) {
      this.onState("connecting");
      let why;
      try {
        const res = await fetch(this.url, {
          headers: { ...this.headers, Accept: "text/event-stream" }, cache: "no-store", signal: this.abort.signal,
        });
        if (res.status === 401 || res.status === 403 || res.status === 404) {
          this.onState(`closed (${res.status})`);
          return;
        }
        if (!res.ok) throw new Error(`HTTP ${res.status}`);
        this.onState("live");
        delay = RETRY_MIN_MS;
        await this.read(res.body.getReader());
        why = "the server ended the stream";
      } catch (e) {
        if (this.closed) return;
        why = e.message || String(e);
      }
      this.onState(`reconnecting (${why})`);
      await new Promise((ok) => setTimeout(ok, delay));
      delay = Math.min(RETRY_MAX_MS, 2 * delay);
    }
  }

  async read(reader) {
    const decoder = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += decoder.decode(value, { stream: true }).replace(/\r\n?/g, "\n");
      let cut;
      while ((cut = buf.indexOf("\n\n")) >= 0) {
        this.dispatch(buf.slice(0, cut));
        buf = buf.slice(cut + 2);
      }
    }
  }

  dispatch(block) {
    let type = "message", id = null;
    const data = [];
    for (const line of block.split("\n")) {
      if (!line || line.startsWith(":")) continue; // a comment (keep-alive)
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
      if (field === "event") type = value;
      else if (field === "data") data.push(value);
      else if (field === "id") id = value;
    }
    if (!data.length) return;
    let parsed;
    try {
      parsed = JSON.parse(data.join("\n"));
    } catch (e) {
      parsed = data.join("\n");
    }
    this.onEvent(type, parsed, id);
  }
}
