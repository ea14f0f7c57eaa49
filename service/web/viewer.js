// The page's 3D viewer (three.js, vendored in ./vendor): shapes from
// GET /shapes/{id}/geometry?format=json, surfaces shaded, curves as lines, 2D shapes flat
// (z = 0); several at once in their own colours; a per-vertex colour map with its legend and
// a field of arrows (a gradient). Mouse: left rotates, wheel zooms, right pans.
import * as T from "./vendor/three-viewer.min.js";

// viridis at five stops: the colour of t in [0, 1]
const STOPS = [[0.267, 0.005, 0.329], [0.231, 0.322, 0.545], [0.129, 0.569, 0.549], [0.369, 0.788, 0.384],
               [0.993, 0.906, 0.144]];

export function colourOf(t) {
  const x = Math.min(Math.max(t, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(x), STOPS.length - 2), f = x - i;
  return STOPS[i].map((c, k) => c + f * (STOPS[i + 1][k] - c));
}

function xyz(v) {
  return [v[0], v[1], v.length > 2 ? v[2] : 0];
}

export class Viewer {
  constructor(canvas, legend) {
    this.canvas = canvas;
    this.legend = legend;
    this.renderer = new T.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.scene = new T.Scene();
    this.scene.background = new T.Color(0xffffff);
    this.camera = new T.PerspectiveCamera(35, 1, 0.001, 1000);
    this.scene.add(new T.AmbientLight(0xffffff, 0.55));
    this.light = new T.DirectionalLight(0xffffff, 1.6);
    this.scene.add(this.light);
    this.controls = new T.OrbitControls(this.camera, canvas);
    this.controls.addEventListener("change", () => this.render());
    this.layers = new T.Group();
    this.scene.add(this.layers);
    this.geometries = new Map(); // shape id -> its geometry JSON
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const w = this.canvas.clientWidth || 600, h = this.canvas.clientHeight || 400;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  render() {
    this.light.position.copy(this.camera.position);
    this.renderer.render(this.scene, this.camera);
  }

  async geometry(id) {
    if (!this.geometries.has(id)) {
      const r = await fetch(`/shapes/${id}/geometry?format=json`);
      if (!r.ok) throw new Error(`${r.status}: the geometry of ${id}`);
      this.geometries.set(id, await r.json());
    }
    return this.geometries.get(id);
  }

  clear() {
    for (const child of [...this.layers.children]) {
      this.layers.remove(child);
      child.traverse((o) => { if (o.geometry) o.geometry.dispose(); if (o.material) o.material.dispose(); });
    }
    this.legend.hidden = true;
    this.render();
  }

  // Draw one shape: `geometry` {vertices, faces | edges | neither}, or a stored shape's id with
  // `vertices` (n, d) to move it (a registration's deformed source). Options: colour
  // (a CSS colour), opacity, values (one number a vertex: coloured by them, with the legend),
  // arrows (n, d) drawn from each vertex, scaled so that the longest is a tenth of the shape.
  async add(shape, options = {}) {
    const g = typeof shape === "string" ? await this.geometry(shape) : shape;
    const vertices = (options.vertices || g.vertices || g.points).map(xyz); // a point set's JSON: points
    const position = new T.Float32BufferAttribute(vertices.flat(), 3);
    const geometry = new T.BufferGeometry();
    geometry.setAttribute("position", position);
    const colour = new T.Color(options.colour || "#4c72b0");
    const opacity = options.opacity ?? 1;
    const transparent = opacity < 1;
    let colours = null;
    if (options.values) {
      const lo = Math.min(...options.values), hi = Math.max(...options.values);
      colours = options.values.map((v) => colourOf(hi > lo ? (v - lo) / (hi - lo) : 0.5)).flat();
      geometry.setAttribute("color", new T.Float32BufferAttribute(colours, 3));
      this.showLegend(options.label || "value", lo, hi);
    }
    let object;
    if (g.faces) {
      geometry.setIndex(g.faces.flat());
      geometry.computeVertexNormals();
      object = new T.Mesh(geometry, new T.MeshStandardMaterial({
        color: colours ? 0xffffff : colour, vertexColors: Boolean(colours), side: T.DoubleSide,
        roughness: 0.75, metalness: 0.0, transparent, opacity, depthWrite: !transparent,
      }));
    } else if (!(g.edges && g.edges.length)) { // vertices alone: a point set
      object = new T.Points(geometry, new T.PointsMaterial({
        size: 4, sizeAttenuation: false, color: colours ? 0xffffff : colour, vertexColors: Boolean(colours),
        transparent, opacity,
      }));
    } else {
      const edges = g.edges;
      geometry.setIndex(edges.flat());
      object = new T.LineSegments(geometry, new T.LineBasicMaterial({
        color: colours ? 0xffffff : colour, vertexColors: Boolean(colours), transparent, opacity,
      }));
      if (colours) { // curves' vertices too, for a colour map that reads on thin lines
        const dots = new T.Points(geometry, new T.PointsMaterial({ size: 4, sizeAttenuation: false,
                                                                  vertexColors: true }));
        object.add(dots);
      }
    }
    object.userData.shape = typeof shape === "string" ? shape : null;
    this.layers.add(object);
    if (options.arrows) this.layers.add(this.arrows(vertices, options.arrows.map(xyz)));
    return object;
  }

  arrows(vertices, vectors) {
    const box = new T.Box3().setFromArray(vertices.flat());
    const size = box.getSize(new T.Vector3()).length() || 1;
    const longest = Math.max(...vectors.map((v) => Math.hypot(...v))) || 1;
    const s = 0.1 * size / longest;
    const ends = [];
    vertices.forEach((p, i) => {
      const v = vectors[i];
      ends.push(...p, p[0] + s * v[0], p[1] + s * v[1], p[2] + s * v[2]);
    });
    const geometry = new T.BufferGeometry();
    geometry.setAttribute("position", new T.Float32BufferAttribute(ends, 3));
    const lines = new T.LineSegments(geometry, new T.LineBasicMaterial({ color: 0xc44e52 }));
    lines.userData.arrows = true;
    return lines;
  }

  showArrows(visible) {
    for (const o of this.layers.children) if (o.userData.arrows) o.visible = visible;
    this.render();
  }

  showLegend(label, lo, hi) {
    this.legend.hidden = false;
    this.legend.querySelector(".legend-label").textContent = label;
    this.legend.querySelector(".legend-lo").textContent = lo.toPrecision(3);
    this.legend.querySelector(".legend-hi").textContent = hi.toPrecision(3);
  }

  // Frame what is drawn: flat shapes seen from above, others from an oblique direction.
  fit() {
    const box = new T.Box3().setFromObject(this.layers);
    if (box.isEmpty()) return this.render();
    const centre = box.getCenter(new T.Vector3()), size = box.getSize(new T.Vector3());
    const radius = 0.5 * size.length() || 1;
    const flat = size.z <= 1e-9 * radius;
    const direction = flat ? new T.Vector3(0, 0, 1) : new T.Vector3(1, 0.8, 1.2).normalize();
    const half = Math.tan((this.camera.fov * Math.PI) / 360); // of the view's height, at distance 1
    // flat: the box's width and height fill the view; else its bounding sphere does
    const distance = flat
      ? 1.1 * Math.max(size.y / 2 / half, size.x / 2 / (half * this.camera.aspect)) || 1
      : 1.05 * radius / Math.sin(Math.atan(half * Math.min(1, this.camera.aspect)));
    this.camera.position.copy(centre).addScaledVector(direction, distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.up.set(0, 1, 0);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
    this.render();
  }
}

const canvas = document.getElementById("viewer");
if (canvas) {
  window.currentsViewer = new Viewer(canvas, document.getElementById("viewer-legend"));
  document.dispatchEvent(new Event("viewer-ready"));
}
