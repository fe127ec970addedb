// sha256 of a File in a worker, in slices, so the page stays responsive; reports progress.
import { sha256 } from "@noble/hashes/sha256";
import { bytesToHex } from "@noble/hashes/utils";

const SLICE = 8 * 1024 * 1024;

self.onmessage = async (event) => {
  const file = event.data.file;
  const h = sha256.create();
  for (let at = 0; at < file.size; at += SLICE) {
    const buf = new Uint8Array(await file.slice(at, at + SLICE).arrayBuffer());
    h.update(buf);
    self.postMessage({ progress: Math.min(1, (at + buf.length) / file.size) });
  }
  self.postMessage({ sha256: bytesToHex(h.digest()) });
};
