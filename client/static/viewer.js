// The preview's 3D view: the latest refinement's GLB in three.js, turned with OrbitControls.
//
// startViewer(canvas, framing) returns null when the browser has no WebGL (the page
// then keeps only the MJPEG image), else {show(buffer), view()}: show() replaces the
// mesh by the GLB in an ArrayBuffer, keeping the camera the user has chosen (the
// camera is fitted to the first mesh only); view() is where the camera is (position,
// target, direction from the target).  framing is {direction, up, yfov_degrees, fill},
// as the preview page gives it: the renders' view (sgi-client --view), so the first
// picture is framed as sgi.render.fit_camera frames the MJPEG image.  parseGlb reads
// the GLB the client writes (one mesh, one triangle primitive, tightly packed
// POSITION and indices).
import * as THREE from "three";
import { OrbitControls } from "/static/OrbitControls.js";

const GLB_MAGIC = 0x46546c67; // "glTF"
const CHUNK_JSON = 0x4e4f534a;
const CHUNK_BIN = 0x004e4942;
const COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
const ARRAYS = { 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };
// Without a camera from the page: azimuth 30, elevation 20 degrees (sgi.render's
// DEFAULT_VIEW, a three-quarter front view of a model facing -z), as the renders.
const DEFAULT_CAMERA = {
  direction: [
    Math.sin(Math.PI / 6) * Math.cos(Math.PI / 9),
    Math.sin(Math.PI / 9),
    -Math.cos(Math.PI / 6) * Math.cos(Math.PI / 9),
  ],
  up: [0, 1, 0],
  yfov_degrees: 30,
  fill: 0.9,
};

export function parseGlb(buffer) {
  const view = new DataView(buffer);
  if (buffer.byteLength < 20 || view.getUint32(0, true) !== GLB_MAGIC) {
    throw new Error("not a GLB file");
  }
  let offset = 12;
  let json = null;
  let bin = null;
  while (offset + 8 <= buffer.byteLength) {
    const length = view.getUint32(offset, true);
    const type = view.getUint32(offset + 4, true);
    const start = offset + 8;
    if (start + length > buffer.byteLength) throw new Error("GLB chunk past the end");
    if (type === CHUNK_JSON) {
      json = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, start, length)));
    } else if (type === CHUNK_BIN) {
      bin = { start, length };
    }
    offset = start + length;
  }
  if (json === null || bin === null) throw new Error("GLB without a JSON or a binary chunk");
  function accessor(index) {
    const a = json.accessors[index];
    const bufferView = json.bufferViews[a.bufferView];
    const Type = ARRAYS[a.componentType];
    const size = COMPONENTS[a.type];
    if (Type === undefined || size === undefined) throw new Error("unsupported GLB accessor");
    const bytes = Type.BYTES_PER_ELEMENT;
    if (bufferView.byteStride && bufferView.byteStride !== size * bytes) {
      throw new Error("interleaved GLB buffers are not supported");
    }
    const begin = bin.start + (bufferView.byteOffset || 0) + (a.byteOffset || 0);
    const end = begin + a.count * size * bytes;
    if (end > bin.start + bin.length) throw new Error("GLB accessor past its buffer");
    return { array: new Type(buffer.slice(begin, end)), size };
  }
  const primitive = json.meshes[0].primitives[0];
  if ((primitive.mode === undefined ? 4 : primitive.mode) !== 4) {
    throw new Error("the GLB's mesh is not triangles");
  }
  const geometry = new THREE.BufferGeometry();
  const position = accessor(primitive.attributes.POSITION);
  geometry.setAttribute("position", new THREE.BufferAttribute(position.array, 3));
  if (primitive.indices !== undefined) {
    geometry.setIndex(new THREE.BufferAttribute(accessor(primitive.indices).array, 1));
  }
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();
  return geometry;
}

// Camera position and orbit target that frame `positions` (a flat xyz array) seen from
// `direction`: sgi.render.fit_camera's rule.  The camera aims at the middle of the
// model's extent across the view and backs off until every vertex projects within
// `fill` of the frame's half-extents; it orbits about the middle of the depth too.
export function fitCamera(positions, camera, aspect) {
  const z = new THREE.Vector3(...camera.direction).normalize();
  const up = new THREE.Vector3(...camera.up);
  const x = new THREE.Vector3().crossVectors(up, z);
  if (x.length() < 1e-8) x.crossVectors(new THREE.Vector3(1, 0, 0), z);
  x.normalize();
  const y = new THREE.Vector3().crossVectors(z, x);
  const low = [Infinity, Infinity, Infinity];
  const high = [-Infinity, -Infinity, -Infinity];
  const n = positions.length / 3;
  const a = new Float64Array(n);
  const b = new Float64Array(n);
  const c = new Float64Array(n);
  for (let i = 0; i < n; i++) {
    const px = positions[3 * i];
    const py = positions[3 * i + 1];
    const pz = positions[3 * i + 2];
    a[i] = px * x.x + py * x.y + pz * x.z;
    b[i] = px * y.x + py * y.y + pz * y.z;
    c[i] = px * z.x + py * z.y + pz * z.z;
    const values = [a[i], b[i], c[i]];
    for (let k = 0; k < 3; k++) {
      low[k] = Math.min(low[k], values[k]);
      high[k] = Math.max(high[k], values[k]);
    }
  }
  const mid = [0, 1, 2].map((k) => (low[k] + high[k]) / 2);
  const tanY = camera.fill * Math.tan(THREE.MathUtils.degToRad(camera.yfov_degrees) / 2);
  const tanX = tanY * aspect;
  let distance = 0;
  for (let i = 0; i < n; i++) {
    const reach = Math.max(Math.abs(a[i] - mid[0]) / tanX, Math.abs(b[i] - mid[1]) / tanY);
    distance = Math.max(distance, c[i] + reach);
  }
  const centre = new THREE.Vector3().addScaledVector(x, mid[0]).addScaledVector(y, mid[1]);
  const position = centre.clone().addScaledVector(z, distance);
  const target = centre.clone().addScaledVector(z, mid[2]);
  return { position, target, depth: distance - mid[2] };
}

export function startViewer(canvas, framing = DEFAULT_CAMERA) {
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
  } catch (error) {
    return null; // no WebGL context: the MJPEG image stays the preview
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x333333);
  const scene = new THREE.Scene();
  const view = { ...DEFAULT_CAMERA, ...(framing || {}) };
  const camera = new THREE.PerspectiveCamera(view.yfov_degrees, 1, 0.01, 100);
  camera.up.set(...view.up); // before OrbitControls, which orbits about it
  scene.add(camera);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.2));
  const key = new THREE.DirectionalLight(0xffffff, 1.6);
  key.position.set(1, 1, 1);
  camera.add(key); // the key light turns with the camera
  const material = new THREE.MeshStandardMaterial({
    color: 0xb8b8c8,
    roughness: 0.6,
    metalness: 0.0,
    side: THREE.DoubleSide,
  });
  const controls = new OrbitControls(camera, canvas);
  controls.enableDamping = false;
  let mesh = null;

  function resize() {
    const width = canvas.clientWidth || canvas.width;
    const height = canvas.clientHeight || canvas.height;
    if (canvas.width !== Math.round(width * renderer.getPixelRatio())) {
      renderer.setSize(width, height, false);
    }
    camera.aspect = width / Math.max(height, 1);
    camera.updateProjectionMatrix();
  }

  function draw() {
    resize();
    renderer.render(scene, camera);
  }
  controls.addEventListener("change", draw);

  function fit(geometry) {
    resize();
    const framed = fitCamera(geometry.getAttribute("position").array, view, camera.aspect);
    camera.near = Math.max(framed.depth / 100, 1e-6);
    camera.far = framed.depth * 100;
    camera.position.copy(framed.position);
    controls.target.copy(framed.target);
    camera.updateProjectionMatrix();
    controls.update();
  }

  function show(buffer) {
    const geometry = parseGlb(buffer);
    const first = mesh === null;
    if (first) {
      mesh = new THREE.Mesh(geometry, material);
      scene.add(mesh);
    } else {
      mesh.geometry.dispose();
      mesh.geometry = geometry;
    }
    if (first) fit(geometry);
    draw();
  }

  function where() {
    const direction = camera.position.clone().sub(controls.target).normalize();
    return {
      position: camera.position.toArray(),
      target: controls.target.toArray(),
      direction: direction.toArray(),
    };
  }

  window.addEventListener("resize", draw);
  draw();
  return { show, view: where };
}
