// Build the web app into services/api/web/static/ (served by the API under /app/).
// esbuild bundles the ES modules (three.js included) into app.js and the hashing worker into
// hash-worker.js; the pages and the stylesheet are copied; Swagger UI and ReDoc come from
// their npm packages. Files over 16 kB are stored gzipped only (name.gz): the API serves them
// with Content-Encoding: gzip, and the Python package stays small. Nothing is fetched from a
// CDN at run time.
import { build } from "esbuild";
import { copyFileSync, mkdirSync, readFileSync, readdirSync, rmSync, statSync, writeFileSync } from "node:fs";
import { gzipSync } from "node:zlib";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const out = join(here, "..", "services", "api", "web", "static");
const modules = join(here, "node_modules");
rmSync(out, { recursive: true, force: true });
mkdirSync(join(out, "vendor"), { recursive: true });

const common = { bundle: true, minify: true, format: "esm", target: "es2022", legalComments: "none",
                 logLevel: "warning" };
await build({ ...common, entryPoints: [join(here, "src", "main.js")], outfile: join(out, "app.js") });
await build({ ...common, entryPoints: [join(here, "src", "hash-worker.js")],
              outfile: join(out, "hash-worker.js") });
for (const name of ["index.html", "app.css", "docs.html", "docs-init.js", "redoc.html", "redoc-init.js"]) {
  copyFileSync(join(here, "src", name), join(out, name));
}
const vendor = {
  "swagger-ui-bundle.js": join(modules, "swagger-ui-dist", "swagger-ui-bundle.js"),
  "swagger-ui.css": join(modules, "swagger-ui-dist", "swagger-ui.css"),
  "favicon-32x32.png": join(modules, "swagger-ui-dist", "favicon-32x32.png"),
  "redoc.standalone.js": join(modules, "redoc", "bundles", "redoc.standalone.js"),
};
// laz-perf's WebAssembly, which the viewer loads to decode a COPC result (copcstream.js)
copyFileSync(join(modules, "laz-perf", "lib", "web", "laz-perf.wasm"), join(out, "laz-perf.wasm"));
for (const [name, path] of Object.entries(vendor)) copyFileSync(path, join(out, "vendor", name));

let total = 0;
function compress(dir) {
  for (const name of readdirSync(dir)) {
    const path = join(dir, name);
    if (statSync(path).isDirectory()) { compress(path); continue; }
    if (statSync(path).size > 16 * 1024 && !name.endsWith(".png")) {
      writeFileSync(`${path}.gz`, gzipSync(readFileSync(path), { level: 9 }));
      rmSync(path);
      total += statSync(`${path}.gz`).size;
      console.log(`${path.slice(out.length + 1)}.gz ${(statSync(`${path}.gz`).size / 1024).toFixed(0)} kB`);
    } else {
      total += statSync(path).size;
    }
  }
}
compress(out);
console.log(`static/: ${(total / 1024).toFixed(0)} kB in all`);
