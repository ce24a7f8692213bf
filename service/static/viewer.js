// The 3D viewer of a finished job: skinned mesh, skeleton (joint names on hover), the
// ragdoll's bodies as their true shapes, swing cones, the test animation and the physics
// preview. Bodies and cones hang on their bones, so they follow whatever animation plays.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const Y_UP = new THREE.Vector3(0, 1, 0);
const BODY_OPACITY = 0.45;
const CONE_OPACITY = 0.3;
const CONE_SEGMENTS = 48;

/** Rotation taking the mesh's up axis onto +Y, as the exporter does (half turn about X
 * when up is -Y). */
export function upRotation(up) {
  const u = new THREE.Vector3(...up).normalize();
  if (u.dot(Y_UP) < -1 + 1e-6) return new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(1, 0, 0), Math.PI);
  return new THREE.Quaternion().setFromUnitVectors(u, Y_UP);
}

/** A distinct colour per body index. */
export function bodyColor(i) {
  return new THREE.Color().setHSL((i * 0.618034) % 1, 0.75, 0.55);
}

/** three.js geometry of a ragdoll.json shape, in the body's frame. */
export function shapeGeometry(shape) {
  switch (shape.type) {
    case 'capsule': return new THREE.CapsuleGeometry(shape.radius, 2 * shape.half_height, 8, 20);
    case 'sphere': return new THREE.SphereGeometry(shape.radius, 24, 16);
    case 'ellipsoid': {
      const g = new THREE.SphereGeometry(1, 24, 16);
      g.scale(...shape.radii);
      return g;
    }
    case 'box': {
      const [x, y, z] = shape.half_extents;
      return new THREE.BoxGeometry(2 * x, 2 * y, 2 * z);
    }
    default: throw new Error(`unknown body shape ${shape.type}`);
  }
}

/** Elliptic cone of the directions the child's twist axis may swing to: apex at the
 * origin, axis t; tilting toward s2 is a rotation about s1 (limited by swing_span1), and
 * tilting toward s1 one about s2 (swing_span2). */
export function coneGeometry(t, s1, s2, span1, span2, length) {
  const positions = [0, 0, 0];
  for (let k = 0; k <= CONE_SEGMENTS; k++) {
    const phi = (2 * Math.PI * k) / CONE_SEGMENTS;
    const c = Math.cos(phi), s = Math.sin(phi);
    const a = Math.max(span2, 1e-3), b = Math.max(span1, 1e-3);
    const theta = Math.min(1 / Math.sqrt((c / a) ** 2 + (s / b) ** 2), Math.PI * 0.98);
    const side = s1.clone().multiplyScalar(c).add(s2.clone().multiplyScalar(s));
    const d = t.clone().multiplyScalar(Math.cos(theta)).add(side.multiplyScalar(Math.sin(theta)));
    positions.push(...d.multiplyScalar(length).toArray());
  }
  const index = [];
  for (let k = 1; k <= CONE_SEGMENTS; k++) index.push(0, k, k + 1);
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.Float32BufferAttribute(positions, 3));
  g.setIndex(index);
  g.computeVertexNormals();
  return g;
}

export class Viewer {
  constructor(canvas, tooltip, status) {
    this.canvas = canvas;
    this.tooltip = tooltip;
    this.status = status;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x0d0f12);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.camera.position.set(0, 1, 4);
    this.controls = new OrbitControls(this.camera, canvas);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x303040, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(2, 4, 3);
    this.scene.add(sun);
    this.grid = new THREE.GridHelper(10, 20, 0x445566, 0x2a3038);
    this.scene.add(this.grid);
    this.clock = new THREE.Clock();
    this.raycaster = new THREE.Raycaster();
    this.pointer = null;
    this.model = null;
    this.layers = { mesh: true, skeleton: true, bodies: true, cones: false };
    this.animation = 'none';
    canvas.addEventListener('pointermove', (e) => { this.pointer = e; });
    canvas.addEventListener('pointerleave', () => { this.pointer = null; this.tooltip.hidden = true; });
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  /** Load a job's rigged.glb, ragdoll.json and (when present) preview.glb. */
  async load(job, fetchArtifact) {
    this.clear();
    const names = new Set(job.artifacts.map((a) => a.name));
    this.status.textContent = 'loading…';
    const loader = new GLTFLoader();
    const parse = (buf) => new Promise((ok, bad) => loader.parse(buf, '', ok, bad));
    const [rigBuf, doc, previewBuf] = await Promise.all([
      fetchArtifact(job, 'rigged.glb').then((r) => r.arrayBuffer()),
      fetchArtifact(job, 'ragdoll.json').then((r) => r.json()),
      names.has('preview.glb') ? fetchArtifact(job, 'preview.glb').then((r) => r.arrayBuffer()) : null,
    ]);
    const gltf = await parse(rigBuf);
    const preview = previewBuf ? await parse(previewBuf) : null;
    const model = { job, gltf, doc, root: gltf.scene, mixer: new THREE.AnimationMixer(gltf.scene) };
    model.skinned = [];
    gltf.scene.traverse((o) => { if (o.isSkinnedMesh) model.skinned.push(o); });
    // Nodes the physics extensions add (body frames, colliders, joint attachments) are
    // drawn from ragdoll.json instead.
    const bones = model.skinned.length ? model.skinned[0].skeleton.bones : [];
    model.bones = bones;
    model.boneByName = new Map(bones.map((b) => [b.name, b]));
    const rootBone = bones.find((b) => !b.parent || !b.parent.isBone) || gltf.scene;
    model.rootBone = rootBone;
    model.skeleton = new THREE.SkeletonHelper(rootBone);
    model.skeleton.material.depthTest = false;
    model.skeleton.renderOrder = 2;
    this.scene.add(gltf.scene);
    this.scene.add(model.skeleton);
    model.jointMarkers = this.jointMarkers(bones);
    gltf.scene.updateMatrixWorld(true);
    model.bodies = this.bodyMeshes(doc, model.boneByName);
    model.cones = this.coneMeshes(doc, model.boneByName);
    model.clips = {
      test: gltf.animations[0] || null,
      preview: preview && preview.animations[0] ? preview.animations[0] : null,
    };
    this.model = model;
    this.frameModel();
    this.applyLayers();
    this.setAnimation(this.animation);
    this.status.textContent = `${bones.length} joints · ${model.bodies.length} bodies · ` +
      `${doc.constraints.length} joints with limits`;
    window.dispatchEvent(new CustomEvent('viewer-loaded', { detail: this.stats() }));
  }

  jointMarkers(bones) {
    const group = new THREE.Group();
    const size = this.boneScale(bones) * 0.02;
    const geom = new THREE.SphereGeometry(size, 10, 8);
    const mat = new THREE.MeshBasicMaterial({ color: 0xffd166, depthTest: false });
    for (const bone of bones) {
      const m = new THREE.Mesh(geom, mat);
      m.renderOrder = 3;
      m.userData.bone = bone;
      group.add(m);
    }
    this.scene.add(group);
    return group;
  }

  boneScale(bones) {
    const box = new THREE.Box3();
    for (const b of bones) box.expandByPoint(b.getWorldPosition(new THREE.Vector3()));
    return Math.max(box.getSize(new THREE.Vector3()).length(), 0.1);
  }

  /** One mesh per ragdoll.json body, parented to its bone at the bind pose. */
  bodyMeshes(doc, boneByName) {
    const rot = upRotation(doc.up_axis);
    return doc.bodies.map((body, i) => {
      const color = bodyColor(i);
      const mesh = new THREE.Mesh(shapeGeometry(body.shape), new THREE.MeshStandardMaterial({
        color, transparent: true, opacity: BODY_OPACITY, depthWrite: false, roughness: 0.6 }));
      const edges = new THREE.LineSegments(new THREE.EdgesGeometry(mesh.geometry, 30),
        new THREE.LineBasicMaterial({ color, transparent: true, opacity: 0.8 }));
      mesh.add(edges);
      mesh.name = `body:${body.name}`;
      mesh.userData.body = body;
      const world = new THREE.Matrix4().compose(
        new THREE.Vector3(...body.position).applyQuaternion(rot),
        rot.clone().multiply(new THREE.Quaternion(...body.rotation)), new THREE.Vector3(1, 1, 1));
      this.attach(mesh, boneByName.get(body.bone), world);
      return mesh;
    });
  }

  /** One swing cone per cone-twist constraint, at its pivot, fixed in the parent's bone. */
  coneMeshes(doc, boneByName) {
    const rot = upRotation(doc.up_axis);
    const bodies = new Map(doc.bodies.map((b, i) => [b.name, { ...b, index: i }]));
    const v = (a) => new THREE.Vector3(...a).applyQuaternion(rot);
    return doc.constraints.map((c) => {
      const child = bodies.get(c.child), parent = bodies.get(c.parent);
      const pivot = v(c.pivot);
      const length = Math.max(v(child.position).distanceTo(pivot) * 1.3, 0.02);
      const geom = coneGeometry(v(c.twist_axis).normalize(), v(c.swing_axis1).normalize(),
        v(c.swing_axis2).normalize(), c.swing_span1, c.swing_span2, length);
      const mesh = new THREE.Mesh(geom, new THREE.MeshBasicMaterial({
        color: bodyColor(child.index), transparent: true, opacity: CONE_OPACITY,
        side: THREE.DoubleSide, depthWrite: false }));
      mesh.name = `cone:${c.child}`;
      this.attach(mesh, boneByName.get(parent.bone), new THREE.Matrix4().makeTranslation(pivot));
      return mesh;
    });
  }

  /** Put ``obj`` under ``bone`` (the scene when missing) so its world matrix is ``world``. */
  attach(obj, bone, world) {
    const parent = bone || this.model?.root || this.scene;
    parent.updateWorldMatrix(true, false);
    const local = parent.matrixWorld.clone().invert().multiply(world);
    local.decompose(obj.position, obj.quaternion, obj.scale);
    parent.add(obj);
  }

  frameModel() {
    const box = new THREE.Box3();
    for (const m of this.model.skinned) box.expandByObject(m);
    if (box.isEmpty()) box.setFromObject(this.model.root);
    const size = box.getSize(new THREE.Vector3());
    const centre = box.getCenter(new THREE.Vector3());
    const radius = Math.max(size.length() / 2, 0.05);
    this.grid.position.y = box.min.y;
    this.grid.scale.setScalar(radius);
    this.controls.target.copy(centre);
    this.camera.near = radius / 100;
    this.camera.far = radius * 100;
    this.camera.position.copy(centre).add(new THREE.Vector3(0.35, 0.25, 1).normalize()
      .multiplyScalar(radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.1));
    this.camera.updateProjectionMatrix();
    this.controls.update();
  }

  setLayer(name, on) {
    this.layers[name] = on;
    this.applyLayers();
  }

  applyLayers() {
    const m = this.model;
    if (!m) return;
    for (const s of m.skinned) s.visible = this.layers.mesh;
    m.skeleton.visible = this.layers.skeleton;
    m.jointMarkers.visible = this.layers.skeleton;
    for (const b of m.bodies) b.visible = this.layers.bodies;
    for (const c of m.cones) c.visible = this.layers.cones;
  }

  /** 'none' (bind pose), 'test' (the GLB's limb wave) or 'preview' (the MuJoCo drop). */
  setAnimation(which) {
    this.animation = which;
    const m = this.model;
    if (!m) return;
    m.mixer.stopAllAction();
    m.action = null;
    const clip = m.clips[which];
    if (clip) {
      m.action = m.mixer.clipAction(clip);
      m.action.reset().play();
    } else {
      m.root.traverse((o) => { if (o.isBone) o.pose?.(); });
      for (const s of m.skinned) s.skeleton.pose();
    }
  }

  clear() {
    if (!this.model) return;
    const m = this.model;
    m.mixer.stopAllAction();
    this.scene.remove(m.root, m.skeleton, m.jointMarkers);
    m.root.traverse((o) => { o.geometry?.dispose(); });
    this.model = null;
  }

  frame() {
    const dt = this.clock.getDelta();
    const m = this.model;
    if (m) {
      m.mixer.update(dt);
      for (const marker of m.jointMarkers.children) marker.userData.bone.getWorldPosition(marker.position);
      this.hover();
    }
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  hover() {
    const m = this.model;
    if (!this.pointer || !m.jointMarkers.visible) { this.tooltip.hidden = true; return; }
    const r = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((this.pointer.clientX - r.left) / r.width) * 2 - 1,
      -((this.pointer.clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const hit = this.raycaster.intersectObjects(m.jointMarkers.children, false)[0];
    if (!hit) { this.tooltip.hidden = true; return; }
    this.tooltip.hidden = false;
    this.tooltip.textContent = hit.object.userData.bone.name;
    this.tooltip.style.left = `${this.pointer.clientX - r.left + 12}px`;
    this.tooltip.style.top = `${this.pointer.clientY - r.top + 12}px`;
  }

  /** Screen position (CSS pixels in the canvas) of a joint, for tests and tooling. */
  jointScreen(name) {
    const bone = this.model?.boneByName.get(name);
    if (!bone) return null;
    const p = bone.getWorldPosition(new THREE.Vector3()).project(this.camera);
    const r = this.canvas.getBoundingClientRect();
    return { x: r.left + ((p.x + 1) / 2) * r.width, y: r.top + ((1 - p.y) / 2) * r.height };
  }

  /** What is on screen, for the browser tests. */
  stats() {
    const m = this.model;
    if (!m) return null;
    return {
      job: m.job.id,
      joints: m.bones.length,
      skeletonBones: m.skeleton.bones.length,
      bodies: m.bodies.length,
      cones: m.cones.length,
      animation: this.animation,
      hasPreview: Boolean(m.clips.preview),
      hasTest: Boolean(m.clips.test),
      time: m.action ? m.action.time : 0,
      rootPosition: m.rootBone.getWorldPosition(new THREE.Vector3()).toArray(),
    };
  }
}
