// The 3D view of a completed cloud: three.js points, coloured as captured or by provenance
// (observed / restored), the GLB mesh on a toggle. A COPC cloud is streamed in (grow() as its
// nodes arrive, coarse levels first); a PLY one is given whole. Level of detail: while the camera moves a
// decimated copy is drawn, the full cloud once it stops; the copy's size is calibrated on
// the first full frame's time (about LOD_FRAME_MS a frame, between LOD_MIN and LOD_POINTS
// points), so a software renderer gets a small copy and a GPU a large one. Frames are drawn
// on demand, never in a busy loop, so the page stays responsive with millions of points.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

export const OBSERVED = [59, 125, 216];
export const RESTORED = [232, 85, 43];
const LOD_POINTS = 500_000;
const LOD_MIN = 20_000;
const LOD_FRAME_MS = 40;

function provenanceColours(cloud) {
  const out = new Uint8Array(cloud.count * 3);
  for (let i = 0; i < cloud.count; i++) out.set(cloud.synthesised[i] ? RESTORED : OBSERVED, i * 3);
  return out;
}

function capturedColours(cloud) {
  if (cloud.colors) return cloud.colors;
  const out = new Uint8Array(cloud.count * 3).fill(200);
  return out;
}

function geometryOf(positions, colours) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  g.setAttribute("color", new THREE.BufferAttribute(colours, 3, true));
  g.computeBoundingSphere();
  return g;
}

function decimate(array, stride, width) {
  const n = Math.floor(array.length / width / stride);
  const out = new array.constructor(n * width);
  for (let i = 0; i < n; i++) out.set(array.subarray(i * stride * width, i * stride * width + width), i * width);
  return out;
}

// a streamed cloud (copcstream.js): arrays for every point, `count` of them filled so far.
// Both geometries share the attributes: the full one draws every point that has arrived, the
// moving one a prefix (COPC nodes arrive coarse level first, so a prefix is an even subset).
function streamedGeometries(viewer, cloud) {
  const n = cloud.total;
  viewer.colours = { captured: cloud.colors, provenance: new Uint8Array(n * 3) };
  viewer.attributes = { position: new THREE.BufferAttribute(cloud.positions, 3),
                        captured: new THREE.BufferAttribute(cloud.colors, 3, true),
                        provenance: new THREE.BufferAttribute(viewer.colours.provenance, 3, true) };
  const [ox, oy, oz] = cloud.origin;
  const lo = new THREE.Vector3(cloud.min[0] - ox, cloud.min[1] - oy, cloud.min[2] - oz);
  const hi = new THREE.Vector3(cloud.max[0] - ox, cloud.max[1] - oy, cloud.max[2] - oz);
  const sphere = new THREE.Sphere(lo.clone().add(hi).multiplyScalar(0.5), lo.distanceTo(hi) / 2);
  const make = () => {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", viewer.attributes.position);
    g.setAttribute("color", viewer.attributes.captured);
    g.boundingSphere = sphere.clone();
    g.setDrawRange(0, 0);
    return g;
  };
  viewer.full = make();
  viewer.coarse = make();
  viewer.shown = 0;
  viewer.movingPoints = LOD_POINTS;
  // while nodes arrive, a prefix is drawn that takes about STREAM_FRAME_MS a frame, at most
  // twice a second: a full frame of millions of points would hold up the stream
  viewer.loading = true;
  viewer.streamBudget = LOD_POINTS;
  viewer.lastDraw = 0;
}

const STREAM_FRAME_MS = 250;
const STREAM_MAX_POINTS = 2_000_000;

export class CloudViewer {
  constructor(canvas, cloud) {
    this.canvas = canvas;
    this.cloud = cloud;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    // colours go to the screen as stored (as captured; the legend's provenance colours), not
    // re-encoded from linear light
    this.renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color().setRGB(0x15 / 255, 0x17 / 255, 0x1a / 255,
                                                     THREE.LinearSRGBColorSpace);
    this.scene.add(new THREE.AmbientLight(0xffffff, 1.2));
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.5));
    const sun = new THREE.DirectionalLight(0xffffff, 2.5);
    sun.position.set(1, -1, 2);
    this.scene.add(sun);
    this.mode = "captured";
    this.streaming = cloud.total !== undefined;
    if (this.streaming) {
      streamedGeometries(this, cloud);
    } else {
      this.colours = { captured: capturedColours(cloud), provenance: provenanceColours(cloud) };
      this.full = geometryOf(cloud.positions, this.colours.captured);
      this.stride = Math.max(1, Math.ceil(cloud.count / LOD_POINTS));
      this.coarse = this.stride > 1 ? geometryOf(decimate(cloud.positions, this.stride, 3),
                                                 decimate(this.colours.captured, this.stride, 3)) : this.full;
      this.movingPoints = Math.ceil(cloud.count / this.stride);
    }
    const sphere = this.full.boundingSphere;
    const size = Math.max(sphere.radius, 0.1);
    this.material = new THREE.PointsMaterial({ size: size / 300, vertexColors: true, sizeAttenuation: true });
    this.points = new THREE.Points(this.full, this.material);
    this.scene.add(this.points);
    this.camera = new THREE.PerspectiveCamera(50, 1, size / 1000, size * 100);
    this.camera.up.set(0, 0, 1);
    this.camera.position.copy(sphere.center).add(new THREE.Vector3(size * 0.8, -size * 1.7, size * 0.8));
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.copy(sphere.center);
    this.controls.addEventListener("start", () => { this.points.geometry = this.coarse; });
    this.controls.addEventListener("change", () => this.requestFrame());
    this.controls.addEventListener("end", () => {
      this.points.geometry = this.loading ? this.coarse : this.full;
      this.requestFrame();
    });
    this.resize = () => {
      const w = canvas.clientWidth || 800, h = canvas.clientHeight || 520;
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
      this.requestFrame();
    };
    this.observer = new ResizeObserver(this.resize);
    this.observer.observe(canvas);
    this.resize();
    this.controls.update();
    if (this.streaming) this.grow(cloud.count);
  }

  // A streamed cloud has `count` points now: upload the new ones, draw them.
  grow(count) {
    const from = this.shown;
    if (count <= from) return;
    const flags = this.cloud.synthesised, prov = this.colours.provenance;
    for (let i = from; i < count; i++) prov.set(flags[i] ? RESTORED : OBSERVED, i * 3);
    for (const a of Object.values(this.attributes)) {
      a.addUpdateRange(from * 3, (count - from) * 3);
      a.needsUpdate = true;
    }
    this.shown = count;
    this.full.setDrawRange(0, count);
    if (!this.loading) {
      this.coarse.setDrawRange(0, Math.min(count, this.movingPoints));
      this.requestFrame();
      return;
    }
    const drawn = Math.min(count, this.streamBudget);
    this.coarse.setDrawRange(0, drawn);
    this.points.geometry = this.coarse;
    const now = performance.now();
    if (drawn !== this.lastDrawn && now - this.lastDraw > 500) {
      this.lastDrawn = drawn;
      this.lastDraw = now;
      this.requestFrame();
    }
  }

  // The first points have arrived and are drawn: size the streaming prefix from their frame.
  startStream() {
    this.calibrate();
    this.streamBudget = Math.max(LOD_MIN, Math.min(STREAM_MAX_POINTS,
      Math.round(this.movingPoints * STREAM_FRAME_MS / LOD_FRAME_MS)));
  }

  // Every node has arrived: the full cloud from now on, the prefix while the camera moves.
  finishStream() {
    this.loading = false;
    this.coarse.setDrawRange(0, Math.min(this.shown, this.movingPoints));
    this.points.geometry = this.full;
    this.requestFrame();
  }

  requestFrame() {
    if (this.pending) return;
    this.pending = requestAnimationFrame(() => { this.pending = null; this.frame(); });
  }

  frame() { this.renderer.render(this.scene, this.camera); }

  // Draw a full frame, wait for it, and size the moving copy from its time; return the ms.
  // The first frame also compiles shaders and uploads the buffers: when it is slow, a second
  // one is timed.
  calibrate() {
    const gl = this.renderer.getContext();
    const timed = () => {
      const t = performance.now();
      this.frame();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
      return performance.now() - t;
    };
    const n = this.streaming ? this.shown : this.cloud.count;
    let ms = timed();
    if (n * LOD_FRAME_MS / ms < LOD_POINTS) ms = timed();
    const target = Math.max(LOD_MIN, Math.min(LOD_POINTS, Math.round(n * LOD_FRAME_MS / Math.max(ms, 1))));
    if (this.streaming) { // the moving copy is the prefix of that many points
      this.movingPoints = target;
      this.coarse.setDrawRange(0, Math.min(this.shown, target));
      return ms;
    }
    const stride = Math.max(1, Math.ceil(n / target));
    if (stride !== this.stride) {
      if (this.coarse !== this.full) this.coarse.dispose();
      this.stride = stride;
      this.coarse = stride > 1 ? geometryOf(decimate(this.cloud.positions, stride, 3),
                                            decimate(this.colours[this.mode], stride, 3)) : this.full;
    }
    this.movingPoints = Math.ceil(n / this.stride);
    return ms;
  }

  setMode(mode) {
    this.mode = mode;
    if (this.streaming) {
      this.full.setAttribute("color", this.attributes[mode]);
      this.coarse.setAttribute("color", this.attributes[mode]);
      this.requestFrame();
      return;
    }
    const c = this.colours[mode];
    this.full.setAttribute("color", new THREE.BufferAttribute(c, 3, true));
    if (this.coarse !== this.full) {
      this.coarse.setAttribute("color", new THREE.BufferAttribute(decimate(c, this.stride, 3), 3, true));
    }
    this.requestFrame();
  }

  async loadMesh(url) {
    const gltf = await new GLTFLoader().loadAsync(url);
    const mesh = gltf.scene;
    // the GLB is glTF's y-up (x, z, -y) relative to its own origin (asset.extras.origin):
    // turn it back to z up and place that origin relative to the cloud's
    const origin = gltf.asset?.extras?.origin || [0, 0, 0];
    const [ox, oy, oz] = this.cloud.origin;
    mesh.rotation.x = Math.PI / 2;
    mesh.position.set(origin[0] - ox, origin[1] - oy, origin[2] - oz);
    mesh.traverse((o) => {
      if (o.isMesh) {
        if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
        const coloured = !!o.geometry.attributes.color;
        o.material = new THREE.MeshStandardMaterial({ vertexColors: coloured,
                                                      color: coloured ? 0xffffff : 0xc8b89a,
                                                      side: THREE.DoubleSide, roughness: 0.9 });
      }
    });
    this.mesh = mesh;
    this.mesh.visible = false;
    this.scene.add(mesh);
  }

  showMesh(on) {
    if (this.mesh) this.mesh.visible = on;
    this.points.visible = !on;
    this.requestFrame();
  }

  // Draw `n` frames of a full turn around the cloud with the full geometry, waiting for the
  // GPU each time; return the frame times in ms (the browser test reports them).
  measure(n = 20, geometry = "full") {
    this.points.geometry = geometry === "coarse" ? this.coarse : this.full;
    const gl = this.renderer.getContext();
    const px = new Uint8Array(4);
    const times = [];
    const target = this.controls.target;
    const offset = this.camera.position.clone().sub(target);
    for (let i = 0; i < n; i++) {
      offset.applyAxisAngle(new THREE.Vector3(0, 0, 1), (2 * Math.PI) / n);
      this.camera.position.copy(target).add(offset);
      this.camera.lookAt(target);
      const t = performance.now();
      this.frame();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      times.push(performance.now() - t);
    }
    this.points.geometry = this.full;
    return times;
  }

  dispose() {
    this.observer.disconnect();
    this.controls.dispose();
    this.renderer.dispose();
    this.full.dispose();
    if (this.coarse !== this.full) this.coarse.dispose();
  }
}
