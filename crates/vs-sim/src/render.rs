//! Headless wgpu renderer of the city, the target car and any distractor cars (SPEC
//! section 1; distractors: issue 36's `stress.traffic`).
//!
//! Many views are drawn in ONE submit with ONE readback: every view gets a layer of 2D
//! array render targets (one render pass per view, per-view uniforms at a dynamic
//! offset); the used layers are copied into one staging buffer, which is mapped once. Geometry is low-poly; the detail
//! (facade windows, bricks, asphalt, lane markings, crosswalks, sidewalks, grass) is
//! procedural in the fragment shader. Static geometry is grouped into spatial chunks that
//! are frustum-culled on the CPU per view.
//!
//! Every car in a view has its own uniform slot (the view's camera, the car's pose); the
//! target's is the view's slot `i` as before distractors existed, so a view without them
//! draws exactly as before. Outputs per view: RGB, an instance mask ([`INSTANCE_CAR`] on the
//! target car only, never on a distractor) and the
//! camera-frame depth Z in metres (`f32::INFINITY` where nothing was drawn). The projection
//! is exactly [`CameraIntrinsics::project`]: pixel (u, v) covers [u, u+1) x [v, v+1) and is
//! sampled at its centre, row 0 is the top row.
//!
//! Adapter choice: Vulkan first (Mesa lavapipe on CPU-only machines), then GL (EGL +
//! llvmpipe); `VSERVO_WGPU_BACKEND=vulkan|gl` forces one.

/// The meshes (plain geometry, shared with the car models), at their old path.
pub use crate::mesh;

use std::path::Path;
use std::sync::{Arc, Mutex};

use bytemuck::{Pod, Zeroable};
use nalgebra::{Isometry3, Matrix4, Point3, Translation3, UnitQuaternion, Vector3};

use crate::camera::{CameraIntrinsics, CameraMount};
use crate::cars::{car_meshes, car_models};
use crate::city::{prop_dims, City, PropKind};
use crate::frame::{Frame, View, INSTANCE_CAR, INSTANCE_NONE, MAX_OTHER_CARS};
use mesh::{mat, Mesh, Paint, Vertex};

/// Errors of the renderer.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No usable graphics adapter (no GPU driver and no software rasterizer).
    #[error(
        "no graphics adapter found (tried {tried}); install a software renderer: \
         `apt-get install libvulkan1 mesa-vulkan-drivers` (Vulkan / lavapipe) or \
         `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri` (GL / EGL llvmpipe)"
    )]
    NoAdapter { tried: String },
    /// `VSERVO_WGPU_BACKEND` holds something other than `vulkan` or `gl`.
    #[error("VSERVO_WGPU_BACKEND={0:?} is not one of \"vulkan\", \"gl\"")]
    BadBackend(String),
    /// `VSERVO_RENDER_LANES` holds something other than a count from 1 to 16.
    #[error("VSERVO_RENDER_LANES={0:?} is not a number of renderers from 1 to {MAX_LANES}")]
    BadLanes(String),
    /// The adapter refused to create a device.
    #[error("creating the wgpu device on {adapter}: {source}")]
    Device {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },
    /// The intrinsics cannot be rendered (zero size, non-finite or non-positive focal
    /// length, near/far out of order, or an image larger than the adapter's textures).
    #[error("cannot render with intrinsics {intrinsics:?}: {reason}")]
    BadIntrinsics {
        intrinsics: CameraIntrinsics,
        reason: String,
    },
    /// The city cannot be drawn (no roads, or non-finite coordinates).
    #[error("cannot render this city: {0}")]
    BadCity(String),
    /// A view references a car model that does not exist.
    #[error("view {view}: car model {model} out of range (there are {count} models)")]
    BadCarModel {
        view: usize,
        model: usize,
        count: usize,
    },
    /// A view contains a non-finite pose.
    #[error("view {view}: pose is not finite")]
    NonFiniteView { view: usize },
    /// Creating the shaders, pipelines or targets failed on this adapter.
    #[error("setting up the renderer on {adapter}: {message}")]
    Setup { adapter: String, message: String },
    /// Mapping the readback buffer failed.
    #[error("reading back the rendered frames failed: {0}")]
    Readback(String),
    /// Writing an image file failed.
    #[error("writing {path}: {source}")]
    Image {
        path: String,
        #[source]
        source: image::ImageError,
    },
}

/// Largest side of a culling chunk of static geometry, metres.
const CHUNK_SIZE: f32 = 40.0;
/// Most views per submit (layers of the render targets).
const MAX_VIEWS_PER_SUBMIT: usize = 64;
/// Most renderers (lanes) one [`Renderer`] draws a batch with.
const MAX_LANES: usize = 16;
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
/// Camera-frame depth as raw f32 bits: integer targets are renderable on every backend
/// (R32Float is not on GL) and the bits come back exactly.
const DEPTH_LIN_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Uniform slots per view: the target car's (slot `i` for view `i`, as before distractors
/// existed) and one per distractor (from slot `max_views + i * MAX_OTHER_CARS`).
const SLOTS_PER_VIEW: usize = 1 + MAX_OTHER_CARS;

/// One draw: pipeline, first index, index count, uniform slot (dynamic offset / stride).
type Draw = (Group, u32, u32, u32);

/// Per-view uniform block (must match `View` in shader.wgsl). One per car drawn in a view:
/// the camera fields are the view's, `car` and `car_roads` the car's; `car_roads.z` is 0
/// for the target car and 1 for a distractor (which the shader leaves out of the
/// instance mask).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    car: [[f32; 4]; 4],
    cam_z: [f32; 4],
    cam_pos: [f32; 4],
    right: [f32; 4],
    down: [f32; 4],
    fwd: [f32; 4],
    intr: [f32; 4],
    car_roads: [f32; 4],
}

/// Scene uniform block (must match `Scene` in shader.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SceneUniform {
    road: [f32; 4],
    ext: [f32; 4],
    sun: [f32; 4],
}

/// Pipelines (fragment entry points), in drawing order: near occluders first so that
/// early depth testing rejects hidden ground fragments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Group {
    Generic = 0,
    Facade = 1,
    Ground = 2,
    Shadow = 3,
    Sky = 4,
}
const GROUPS: usize = 5;
const ENTRY_POINTS: [&str; GROUPS] = [
    "fs_generic",
    "fs_facade",
    "fs_ground",
    "fs_shadow",
    "fs_sky",
];

fn group_of(material: u32) -> Group {
    match material & 0xff {
        mat::FACADE => Group::Facade,
        mat::GROUND => Group::Ground,
        mat::SHADOW => Group::Shadow,
        mat::SKY => Group::Sky,
        _ => Group::Generic,
    }
}

/// A culling chunk: per-group index ranges and its world AABB (centre, half extents).
#[derive(Clone, Copy, Debug)]
struct Chunk {
    ranges: [(u32, u32); GROUPS],
    center: [f32; 3],
    half: [f32; 3],
}

/// Index ranges of one car model: body (generic pipeline) and contact shadow.
#[derive(Clone, Copy, Debug)]
struct CarRanges {
    body: (u32, u32),
    shadow: (u32, u32),
}

/// Render targets: 2D array textures with one layer per view of a submit. Every view is
/// drawn by its own render pass into its own layer at the same pixel position, so a
/// view's pixels do not depend on which other views share its batch.
struct Targets {
    color: wgpu::Texture,
    lin: wgpu::Texture,
    /// Per-layer attachment views: (color, linear depth, z-buffer).
    layers: Vec<(wgpu::TextureView, wgpu::TextureView, wgpu::TextureView)>,
}

type MapResult = Arc<Mutex<Option<Result<(), wgpu::BufferAsyncError>>>>;

/// The headless renderer. Create once per city; `render` is called from one thread at a
/// time (the type is `Send`, so it can be moved into a vectorised runner).
pub struct Renderer {
    intrinsics: CameraIntrinsics,
    adapter_info: wgpu::AdapterInfo,
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipelines: Vec<wgpu::RenderPipeline>,
    bind_group: wgpu::BindGroup,
    view_buf: wgpu::Buffer,
    view_stride: u64,
    vertex_buf: wgpu::Buffer,
    index_buf: wgpu::Buffer,
    chunks: Vec<Chunk>,
    /// Index ranges of the car models and of the sky triangle.
    car_ranges: Vec<CarRanges>,
    /// Road centre lines (for the car's contact shadow).
    road_xs: Vec<f32>,
    road_ys: Vec<f32>,
    sky_range: (u32, u32),
    targets: Targets,
    staging: wgpu::Buffer,
    max_views: usize,
    map_result: MapResult,
    // Reused scratch (no per-call allocation in steady state).
    uniform_bytes: Vec<u8>,
    /// Per view: its draws, in drawing order.
    draws: Vec<Vec<Draw>>,
    triangles_static: usize,
    /// Frustum culling on (off only in tests, to check that culling changes no pixel).
    cull: bool,
    /// The city's ground box (min x, min y, max x, max y).
    extent: [f32; 4],
    /// Further renderers of the same city and intrinsics, each on its own device: a batch's
    /// views are split between this renderer and these, each drawing its share in its own
    /// thread. A software rasterizer runs a submit's work largely on one thread (recording,
    /// binning, the readback copy), so two lanes keep two cores busy.
    /// A view's pixels do not depend on the lane that draws it.
    lanes: Vec<Renderer>,
}

impl Renderer {
    /// Upload `city` and the car models and build the pipeline for `intrinsics`, on as many
    /// lanes (devices drawing a batch's views in parallel): `VSERVO_RENDER_LANES` (1 to 16)
    /// when set, else two on a software rasterizer with two or more cores, one on a GPU.
    pub fn new(city: &City, intrinsics: CameraIntrinsics) -> Result<Renderer, RenderError> {
        let first = Self::lane(city, intrinsics)?;
        let lanes = render_lanes(
            std::env::var("VSERVO_RENDER_LANES").ok().as_deref(),
            first.adapter_info.device_type,
            std::thread::available_parallelism().map_or(1, |n| n.get()),
        )?;
        first.with_lanes(city, lanes)
    }

    /// This renderer (of `city`) drawing on `lanes` lanes in all.
    pub(crate) fn with_lanes(mut self, city: &City, lanes: usize) -> Result<Renderer, RenderError> {
        self.lanes.clear();
        for _ in 1..lanes {
            self.lanes.push(Self::lane(city, self.intrinsics)?);
        }
        Ok(self)
    }

    /// How many lanes draw this renderer's batches (1: this renderer alone).
    pub fn lanes(&self) -> usize {
        1 + self.lanes.len()
    }

    /// One lane: a device with the city uploaded and the pipelines built.
    fn lane(city: &City, intrinsics: CameraIntrinsics) -> Result<Renderer, RenderError> {
        validate_intrinsics(&intrinsics)?;
        validate_city(city)?;
        let (adapter, _instance) = pick_adapter()?;
        let adapter_info = adapter.get_info();
        let limits = wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits());
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("vs-sim renderer"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|source| RenderError::Device {
            adapter: describe(&adapter_info),
            source,
        })?;

        let max_dim = limits.max_texture_dimension_2d;
        if intrinsics.width > max_dim || intrinsics.height > max_dim {
            return Err(RenderError::BadIntrinsics {
                intrinsics,
                reason: format!("image larger than the adapter's {max_dim} px textures"),
            });
        }
        // Targets + staging cost 20 bytes per pixel and view; keep them near 64 MiB.
        let per_view = 20 * intrinsics.width as u64 * intrinsics.height as u64;
        let by_memory = ((64u64 << 20) / per_view).clamp(1, MAX_VIEWS_PER_SUBMIT as u64) as u32;
        let max_views = by_memory.min(limits.max_texture_array_layers).max(1) as usize;

        // Validation errors (e.g. a format this backend cannot render) become a
        // `RenderError::Setup` instead of wgpu's default panic.
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);

        // ---- geometry ----
        let (scene_mesh, chunks, car_ranges, sky_range) = build_scene(city);
        let triangles_static = chunks
            .iter()
            .flat_map(|c| c.ranges.iter())
            .map(|r| r.1 as usize / 3)
            .sum();
        let vertex_buf = create_init_buffer(
            &device,
            "vertices",
            bytemuck::cast_slice(&scene_mesh.vertices),
            wgpu::BufferUsages::VERTEX,
        );
        let index_buf = create_init_buffer(
            &device,
            "indices",
            bytemuck::cast_slice(&scene_mesh.indices),
            wgpu::BufferUsages::INDEX,
        );

        // ---- uniforms ----
        let scene_u = scene_uniform(city);
        let scene_buf = create_init_buffer(
            &device,
            "scene",
            bytemuck::bytes_of(&scene_u),
            wgpu::BufferUsages::UNIFORM,
        );
        let align = limits.min_uniform_buffer_offset_alignment as u64;
        let view_stride = (std::mem::size_of::<ViewUniform>() as u64).div_ceil(align) * align;
        let view_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("views"),
            size: view_stride * (max_views * SLOTS_PER_VIEW) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });

        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("vs-sim bgl"),
            entries: &[
                uniform_layout_entry(0, true, std::mem::size_of::<ViewUniform>()),
                uniform_layout_entry(1, false, std::mem::size_of::<SceneUniform>()),
            ],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("vs-sim bg"),
            layout: &bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &view_buf,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<ViewUniform>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: scene_buf.as_entire_binding(),
                },
            ],
        });

        // ---- pipeline ----
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("vs-sim shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("render/shader.wgsl").into()),
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("vs-sim layout"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let attrs =
            wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3, 3 => Uint32];
        let pipelines = ENTRY_POINTS
            .iter()
            .map(|entry| {
                device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                    label: Some(entry),
                    layout: Some(&layout),
                    vertex: wgpu::VertexState {
                        module: &shader,
                        entry_point: Some("vs_main"),
                        compilation_options: Default::default(),
                        buffers: &[Some(wgpu::VertexBufferLayout {
                            array_stride: std::mem::size_of::<Vertex>() as u64,
                            step_mode: wgpu::VertexStepMode::Vertex,
                            attributes: &attrs,
                        })],
                    },
                    primitive: wgpu::PrimitiveState {
                        topology: wgpu::PrimitiveTopology::TriangleList,
                        front_face: wgpu::FrontFace::Ccw,
                        cull_mode: Some(wgpu::Face::Back),
                        ..Default::default()
                    },
                    // Reversed Z (1 at near, 0 at far): clear to 0, keep the greater.
                    depth_stencil: Some(wgpu::DepthStencilState {
                        format: DEPTH_FORMAT,
                        depth_write_enabled: Some(true),
                        depth_compare: Some(wgpu::CompareFunction::GreaterEqual),
                        stencil: Default::default(),
                        bias: Default::default(),
                    }),
                    multisample: Default::default(),
                    fragment: Some(wgpu::FragmentState {
                        module: &shader,
                        entry_point: Some(entry),
                        compilation_options: Default::default(),
                        targets: &[
                            Some(wgpu::ColorTargetState {
                                format: COLOR_FORMAT,
                                blend: None,
                                write_mask: wgpu::ColorWrites::ALL,
                            }),
                            Some(wgpu::ColorTargetState {
                                format: DEPTH_LIN_FORMAT,
                                blend: None,
                                write_mask: wgpu::ColorWrites::ALL,
                            }),
                        ],
                    }),
                    multiview_mask: None,
                    cache: None,
                })
            })
            .collect();

        // ---- targets and readback ----
        let targets = make_targets(&device, &intrinsics, max_views as u32);
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: 2 * layer_bytes(&intrinsics) * max_views as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });

        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Setup {
                adapter: describe(&adapter_info),
                message: e.to_string(),
            });
        }

        Ok(Renderer {
            intrinsics,
            adapter_info,
            device,
            queue,
            pipelines,
            bind_group,
            view_buf,
            view_stride,
            vertex_buf,
            index_buf,
            chunks,
            car_ranges,
            road_xs: city.roads.xs.clone(),
            road_ys: city.roads.ys.clone(),
            sky_range,
            targets,
            staging,
            max_views,
            map_result: Arc::new(Mutex::new(None)),
            uniform_bytes: vec![0; view_stride as usize * max_views * SLOTS_PER_VIEW],
            draws: vec![Vec::new(); max_views],
            triangles_static,
            cull: true,
            extent: city.extent(),
            lanes: Vec::new(),
        })
    }

    /// Which adapter renders (name, backend, device type, driver).
    pub fn adapter_info(&self) -> String {
        describe(&self.adapter_info)
    }

    /// The intrinsics every frame is rendered with.
    pub fn intrinsics(&self) -> &CameraIntrinsics {
        &self.intrinsics
    }

    /// Most views drawn per submit; longer batches are split.
    pub fn max_views_per_submit(&self) -> usize {
        self.max_views
    }

    /// Triangles of the static city (all chunks) — culling draws a small part of it.
    pub fn static_triangles(&self) -> usize {
        self.triangles_static
    }

    /// Triangles drawn for `view` after culling (static scene, car, sky), for profiling:
    /// the software rasterizer's cost grows with it.
    pub fn visible_triangles(&self, view: &View) -> usize {
        let mut list = Vec::new();
        draw_list(
            &self.chunks,
            &self.car_ranges,
            self.sky_range,
            self.extent,
            view,
            &self.intrinsics,
            self.cull,
            (0, 1),
            &mut list,
        );
        list.iter().map(|d| d.2 as usize / 3).sum()
    }

    /// Render `views` and return one [`Frame`] per view.
    pub fn render(&mut self, views: &[View]) -> Result<Vec<Frame>, RenderError> {
        let mut out = Vec::with_capacity(views.len());
        self.render_into(views, &mut out)?;
        Ok(out)
    }

    /// Render `views` into `out` (resized to `views.len()`), reusing its frames' buffers.
    pub fn render_into(&mut self, views: &[View], out: &mut Vec<Frame>) -> Result<(), RenderError> {
        let count = car_models().len();
        for (k, v) in views.iter().enumerate() {
            if v.car_model >= count {
                return Err(RenderError::BadCarModel {
                    view: k,
                    model: v.car_model,
                    count,
                });
            }
            if let Some(o) = v.others.as_slice().iter().find(|o| o.car_model >= count) {
                return Err(RenderError::BadCarModel {
                    view: k,
                    model: o.car_model,
                    count,
                });
            }
            let finite = |m: &Isometry3<f32>| m.to_homogeneous().iter().all(|x| x.is_finite());
            if !finite(&v.world_from_camera)
                || !finite(&v.world_from_car)
                || !v
                    .others
                    .as_slice()
                    .iter()
                    .all(|o| finite(&o.world_from_car))
            {
                return Err(RenderError::NonFiniteView { view: k });
            }
        }
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        out.truncate(views.len());
        for f in out.iter_mut() {
            if f.width != w || f.height != h || f.rgb.len() != (3 * w * h) as usize {
                *f = Frame::new(w, h);
            }
        }
        while out.len() < views.len() {
            out.push(Frame::new(w, h));
        }
        if self.lanes.is_empty() || views.len() < 2 {
            return self.render_chunks(views, out);
        }
        // Contiguous shares, one per lane, drawn side by side; this thread draws the first.
        let mut lanes = std::mem::take(&mut self.lanes);
        let per = views.len().div_ceil(1 + lanes.len());
        let cull = self.cull;
        let result = std::thread::scope(|s| {
            let mut shares = views.chunks(per).zip(out.chunks_mut(per));
            let (first_views, first_out) = shares.next().expect("at least two views");
            let others: Vec<_> = lanes
                .iter_mut()
                .zip(shares)
                .map(|(lane, (v, o))| {
                    lane.cull = cull;
                    s.spawn(move || lane.render_chunks(v, o))
                })
                .collect();
            let mut result = self.render_chunks(first_views, first_out);
            for h in others {
                let r = h.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
                result = result.and(r);
            }
            result
        });
        self.lanes = lanes;
        result
    }

    /// Draw `views` into `out` (as long) on this lane, in submits of at most `max_views`.
    fn render_chunks(&mut self, views: &[View], out: &mut [Frame]) -> Result<(), RenderError> {
        let max = self.max_views;
        for (k, batch) in views.chunks(max).enumerate() {
            let start = k * max;
            self.render_batch(batch, &mut out[start..start + batch.len()])?;
        }
        Ok(())
    }

    fn render_batch(&mut self, views: &[View], out: &mut [Frame]) -> Result<(), RenderError> {
        let n = views.len();
        let k = &self.intrinsics;
        let (w, h) = (k.width, k.height);
        debug_assert!(n <= self.max_views);

        // Per-view uniforms and culled draw lists.
        let stride = self.view_stride as usize;
        let size = std::mem::size_of::<ViewUniform>();
        let proj = projection(k);
        let others_base = self.max_views;
        let mut any_others = false;
        for (i, v) in views.iter().enumerate() {
            let cp = v.world_from_car.translation.vector;
            let roads = [nearest(&self.road_xs, cp.x), nearest(&self.road_ys, cp.y)];
            let u = view_uniform(v, k, &proj, roads);
            self.uniform_bytes[i * stride..i * stride + size]
                .copy_from_slice(bytemuck::bytes_of(&u));
            let first_other = others_base + i * MAX_OTHER_CARS;
            for (j, o) in v.others.as_slice().iter().enumerate() {
                any_others = true;
                let p = o.world_from_car.translation.vector;
                let mut u = u;
                u.car = o.world_from_car.to_homogeneous().into();
                u.car_roads = [
                    nearest(&self.road_xs, p.x),
                    nearest(&self.road_ys, p.y),
                    1.0,
                    0.0,
                ];
                let at = (first_other + j) * stride;
                self.uniform_bytes[at..at + size].copy_from_slice(bytemuck::bytes_of(&u));
            }
            let list = &mut self.draws[i];
            draw_list(
                &self.chunks,
                &self.car_ranges,
                self.sky_range,
                self.extent,
                v,
                k,
                self.cull,
                (i as u32, first_other as u32),
                list,
            );
        }
        self.queue
            .write_buffer(&self.view_buf, 0, &self.uniform_bytes[..n * stride]);
        if any_others {
            let (a, b) = (
                others_base * stride,
                (others_base + n * MAX_OTHER_CARS) * stride,
            );
            self.queue
                .write_buffer(&self.view_buf, a as u64, &self.uniform_bytes[a..b]);
        }

        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("vs-sim frame"),
            });
        let clear = wgpu::Operations {
            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
            store: wgpu::StoreOp::Store,
        };
        for i in 0..n {
            let (color_view, lin_view, depth_view) = &self.targets.layers[i];
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("vs-sim view"),
                color_attachments: &[
                    Some(wgpu::RenderPassColorAttachment {
                        view: color_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: clear,
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: lin_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: clear,
                    }),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(0.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_vertex_buffer(0, self.vertex_buf.slice(..));
            pass.set_index_buffer(self.index_buf.slice(..), wgpu::IndexFormat::Uint32);
            pass.set_bind_group(0, &self.bind_group, &[(i * stride) as u32]);
            let mut bound = None;
            let mut slot = i as u32;
            for &(group, first, count, s) in &self.draws[i] {
                if bound != Some(group) {
                    pass.set_pipeline(&self.pipelines[group as usize]);
                    bound = Some(group);
                }
                if s != slot {
                    pass.set_bind_group(0, &self.bind_group, &[s * stride as u32]);
                    slot = s;
                }
                pass.draw_indexed(first..first + count, 0, 0..1);
            }
        }
        // One copy per target of the n used layers into the staging buffer.
        let lb = layer_bytes(k);
        let bpr = lb / h as u64;
        let lin_offset = lb * n as u64;
        let extent = wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: n as u32,
        };
        for (tex, offset) in [(&self.targets.color, 0u64), (&self.targets.lin, lin_offset)] {
            enc.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: tex,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.staging,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset,
                        bytes_per_row: Some(bpr as u32),
                        rows_per_image: Some(h),
                    },
                },
                extent,
            );
        }
        self.queue.submit(Some(enc.finish()));

        let total = 2 * lin_offset;
        let slot = self.map_result.clone();
        *slot
            .lock()
            .map_err(|_| RenderError::Readback("poisoned map lock".into()))? = None;
        self.staging
            .map_async(wgpu::MapMode::Read, 0..total, move |r| {
                if let Ok(mut s) = slot.lock() {
                    *s = Some(r);
                }
            });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let status = self
            .map_result
            .lock()
            .map_err(|_| RenderError::Readback("poisoned map lock".into()))?
            .take();
        match status {
            Some(Ok(())) => {}
            Some(Err(e)) => return Err(RenderError::Readback(e.to_string())),
            None => return Err(RenderError::Readback("buffer map did not complete".into())),
        }
        {
            let data = self
                .staging
                .get_mapped_range(0..total)
                .map_err(|e| RenderError::Readback(e.to_string()))?;
            let bytes: &[u8] = &data;
            let (color, lin) = bytes.split_at(lin_offset as usize);
            for (i, f) in out.iter_mut().enumerate() {
                unpack_layer(
                    &color[i * lb as usize..],
                    &lin[i * lb as usize..],
                    bpr as usize,
                    f,
                );
            }
        }
        self.staging.unmap();
        Ok(())
    }
}

/// The desired follow view of a car (SPEC section 1, authors' offsets): the quad 26.07 m
/// behind the car (along minus its heading) and 15.05 m above it, yawed to the car's
/// heading, the camera on [`CameraMount::default`]. The car origin is then ~30 m along
/// the optical axis.
pub fn follow_view(world_from_car: &Isometry3<f32>, car_model: usize) -> View {
    let fwd = world_from_car.rotation * Vector3::x();
    let heading = fwd.y.atan2(fwd.x);
    let p = world_from_car.translation.vector;
    let quad = Isometry3::from_parts(
        Translation3::new(
            p.x - 26.07 * heading.cos(),
            p.y - 26.07 * heading.sin(),
            p.z + 15.05,
        ),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading),
    );
    View {
        world_from_camera: quad * CameraMount::default().body_from_camera(),
        car_model,
        world_from_car: *world_from_car,
        others: Default::default(),
    }
}

/// Pose of a car on the ground at (x, y) with `heading` (radians from +x).
pub fn car_pose(x: f32, y: f32, heading: f32) -> Isometry3<f32> {
    Isometry3::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading),
    )
}

/// Write the RGB image of `frame` as a PNG.
pub fn save_png(frame: &Frame, path: impl AsRef<Path>) -> Result<(), RenderError> {
    let path = path.as_ref();
    let img = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone()).ok_or_else(
        || RenderError::Image {
            path: path.display().to_string(),
            source: image::ImageError::Parameter(image::error::ParameterError::from_kind(
                image::error::ParameterErrorKind::DimensionMismatch,
            )),
        },
    )?;
    img.save(path).map_err(|source| RenderError::Image {
        path: path.display().to_string(),
        source,
    })
}

/// Write RGB, the instance mask (white = car) and the depth (near = bright, none = black)
/// side by side as one PNG, for debugging.
pub fn save_debug_png(frame: &Frame, path: impl AsRef<Path>) -> Result<(), RenderError> {
    let path = path.as_ref();
    let (w, h) = (frame.width, frame.height);
    let mut img = image::RgbImage::new(3 * w, h);
    let finite: Vec<f32> = frame
        .depth
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    let (dmin, dmax) = finite
        .iter()
        .fold((f32::MAX, 0.0f32), |(a, b), &d| (a.min(d), b.max(d)));
    for v in 0..h {
        for u in 0..w {
            let i = (v * w + u) as usize;
            img.put_pixel(
                u,
                v,
                image::Rgb([frame.rgb[3 * i], frame.rgb[3 * i + 1], frame.rgb[3 * i + 2]]),
            );
            let m = if frame.instance[i] == INSTANCE_CAR {
                255
            } else {
                0
            };
            img.put_pixel(w + u, v, image::Rgb([m, m, m]));
            let d = frame.depth[i];
            let g = if d.is_finite() && dmax > dmin {
                (255.0 * (1.0 - (d - dmin) / (dmax - dmin))) as u8
            } else if d.is_finite() {
                255
            } else {
                0
            };
            img.put_pixel(2 * w + u, v, image::Rgb([g, g, g]));
        }
    }
    img.save(path).map_err(|source| RenderError::Image {
        path: path.display().to_string(),
        source,
    })
}

// ---------------------------------------------------------------- adapter

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, {} {})",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    )
}

/// How many lanes a renderer draws with: `VSERVO_RENDER_LANES` (`setting`, 1 to 16) when
/// set, else two on a software rasterizer (a CPU adapter such as lavapipe or llvmpipe) with
/// at least two cores, and one on a GPU, whose driver already works beside the calling
/// thread. With one lane a software rasterizer kept 1.2 of 2 cores busy generating dynamics
/// data; see docs/benchmarks.md.
pub(crate) fn render_lanes(
    setting: Option<&str>,
    device: wgpu::DeviceType,
    cores: usize,
) -> Result<usize, RenderError> {
    if let Some(s) = setting.map(str::trim).filter(|s| !s.is_empty()) {
        return match s.parse::<usize>() {
            Ok(n @ 1..=MAX_LANES) => Ok(n),
            _ => Err(RenderError::BadLanes(s.to_string())),
        };
    }
    Ok(if device == wgpu::DeviceType::Cpu {
        cores.clamp(1, 2)
    } else {
        1
    })
}

fn pick_adapter() -> Result<(wgpu::Adapter, wgpu::Instance), RenderError> {
    let order = backend_order(std::env::var("VSERVO_WGPU_BACKEND").ok().as_deref())?;
    let mut tried = Vec::new();
    for (backends, name) in order {
        tried.push(name);
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = backends;
        desc.flags = wgpu::InstanceFlags::empty().with_env();
        let instance = wgpu::Instance::new(desc);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        // Prefer real GPUs, but accept software (CPU) adapters such as lavapipe.
        let rank = |t: wgpu::DeviceType| match t {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        if let Some(a) = adapters
            .into_iter()
            .min_by_key(|a| rank(a.get_info().device_type))
        {
            return Ok((a, instance));
        }
    }
    Err(RenderError::NoAdapter {
        tried: tried.join(", "),
    })
}

fn validate_city(city: &City) -> Result<(), RenderError> {
    let (xs, ys) = (&city.roads.xs, &city.roads.ys);
    if xs.is_empty() || ys.is_empty() {
        return Err(RenderError::BadCity("the road grid has no roads".into()));
    }
    let sorted = |v: &[f32]| v.windows(2).all(|w| w[0] < w[1]) && v.iter().all(|x| x.is_finite());
    if !sorted(xs) || !sorted(ys) {
        return Err(RenderError::BadCity(
            "road lines must be finite and increasing".into(),
        ));
    }
    let finite = |p: &[f32]| p.iter().all(|x| x.is_finite());
    if !city
        .buildings
        .iter()
        .all(|b| finite(&b.min) && finite(&b.max) && finite(&b.color))
        || !city
            .props
            .iter()
            .all(|p| finite(&p.position) && p.heading.is_finite())
        || !city.parks.iter().all(|p| finite(&p.min) && finite(&p.max))
    {
        return Err(RenderError::BadCity(
            "non-finite building, prop or park".into(),
        ));
    }
    Ok(())
}

/// Backends to try, from `VSERVO_WGPU_BACKEND` (unset or empty: Vulkan, then GL).
fn backend_order(var: Option<&str>) -> Result<Vec<(wgpu::Backends, &'static str)>, RenderError> {
    match var.map(str::trim) {
        Some(s) if s.eq_ignore_ascii_case("vulkan") => Ok(vec![(wgpu::Backends::VULKAN, "vulkan")]),
        Some(s) if s.eq_ignore_ascii_case("gl") => Ok(vec![(wgpu::Backends::GL, "gl")]),
        Some(s) if !s.is_empty() => Err(RenderError::BadBackend(s.to_string())),
        _ => Ok(vec![
            (wgpu::Backends::VULKAN, "vulkan"),
            (wgpu::Backends::GL, "gl"),
        ]),
    }
}

fn validate_intrinsics(k: &CameraIntrinsics) -> Result<(), RenderError> {
    let bad = |reason: &str| {
        Err(RenderError::BadIntrinsics {
            intrinsics: *k,
            reason: reason.to_string(),
        })
    };
    if k.width == 0 || k.height == 0 {
        return bad("zero image size");
    }
    if !(k.fx.is_finite() && k.fy.is_finite() && k.fx > 0.0 && k.fy > 0.0) {
        return bad("focal lengths must be finite and positive");
    }
    if !(k.cx.is_finite() && k.cy.is_finite()) {
        return bad("principal point must be finite");
    }
    if !(k.near.is_finite() && k.far.is_finite() && k.near > 0.0 && k.far > k.near) {
        return bad("need 0 < near < far < inf");
    }
    Ok(())
}

fn create_init_buffer(
    device: &wgpu::Device,
    label: &str,
    data: &[u8],
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    use wgpu::util::DeviceExt;
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: data,
        usage,
    })
}

fn make_targets(device: &wgpu::Device, k: &CameraIntrinsics, layers: u32) -> Targets {
    let size = wgpu::Extent3d {
        width: k.width,
        height: k.height,
        depth_or_array_layers: layers,
    };
    let tex = |format, usage, label| {
        device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage,
            view_formats: &[],
        })
    };
    let att = wgpu::TextureUsages::RENDER_ATTACHMENT;
    let color = tex(
        COLOR_FORMAT,
        att | wgpu::TextureUsages::COPY_SRC,
        "color layers",
    );
    let lin = tex(
        DEPTH_LIN_FORMAT,
        att | wgpu::TextureUsages::COPY_SRC,
        "linear depth layers",
    );
    let depth = tex(DEPTH_FORMAT, att, "z-buffer layers");
    let layer_view = |t: &wgpu::Texture, i: u32| {
        t.create_view(&wgpu::TextureViewDescriptor {
            dimension: Some(wgpu::TextureViewDimension::D2),
            base_array_layer: i,
            array_layer_count: Some(1),
            ..Default::default()
        })
    };
    let layers = (0..layers)
        .map(|i| {
            (
                layer_view(&color, i),
                layer_view(&lin, i),
                layer_view(&depth, i),
            )
        })
        .collect();
    Targets { color, lin, layers }
}

/// Bytes of one layer in the staging buffer (rows padded to 256 bytes; both targets are
/// 4 bytes per pixel).
fn layer_bytes(k: &CameraIntrinsics) -> u64 {
    (k.width as u64 * 4).div_ceil(256) * 256 * k.height as u64
}

/// Convert one layer of the readback (RGBA8 with the instance flag in alpha, f32 depth bits)
/// into a [`Frame`].
fn unpack_layer(color: &[u8], lin: &[u8], bpr: usize, f: &mut Frame) {
    let (w, h) = (f.width as usize, f.height as usize);
    for v in 0..h {
        let src_c = &color[v * bpr..v * bpr + 4 * w];
        let src_d = &lin[v * bpr..v * bpr + 4 * w];
        let o = v * w;
        let rgb = &mut f.rgb[3 * o..3 * (o + w)];
        let inst = &mut f.instance[o..o + w];
        let dep = &mut f.depth[o..o + w];
        for u in 0..w {
            let px = &src_c[4 * u..4 * u + 4];
            rgb[3 * u..3 * u + 3].copy_from_slice(&px[..3]);
            inst[u] = if px[3] >= 128 {
                INSTANCE_CAR
            } else {
                INSTANCE_NONE
            };
            let z = f32::from_le_bytes([
                src_d[4 * u],
                src_d[4 * u + 1],
                src_d[4 * u + 2],
                src_d[4 * u + 3],
            ]);
            dep[u] = if z > 0.0 { z } else { f32::INFINITY };
        }
    }
}

// ---------------------------------------------------------------- cameras

/// Camera frame -> clip space. x_ndc = 2u/W - 1 and y_ndc = 1 - 2v/H with (u, v) the
/// continuous pixel coordinates of `CameraIntrinsics::project`; reversed depth.
fn projection(k: &CameraIntrinsics) -> Matrix4<f32> {
    let (w, h) = (k.width as f32, k.height as f32);
    let (n, f) = (k.near, k.far);
    Matrix4::new(
        2.0 * k.fx / w,
        0.0,
        2.0 * k.cx / w - 1.0,
        0.0,
        0.0,
        -2.0 * k.fy / h,
        1.0 - 2.0 * k.cy / h,
        0.0,
        0.0,
        0.0,
        -n / (f - n),
        n * f / (f - n),
        0.0,
        0.0,
        1.0,
        0.0,
    )
}

fn v4(v: Vector3<f32>, w: f32) -> [f32; 4] {
    [v.x, v.y, v.z, w]
}

fn view_uniform(
    v: &View,
    k: &CameraIntrinsics,
    proj: &Matrix4<f32>,
    car_roads: [f32; 2],
) -> ViewUniform {
    let cam_from_world = v.world_from_camera.inverse().to_homogeneous();
    let vp = proj * cam_from_world;
    let car = v.world_from_car.to_homogeneous();
    let r = v.world_from_camera.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = v.world_from_camera.translation.vector;
    let row_z = cam_from_world.row(2);
    ViewUniform {
        view_proj: vp.into(),
        car: car.into(),
        cam_z: [row_z[0], row_z[1], row_z[2], row_z[3]],
        cam_pos: v4(t, 1.0),
        right: v4(m.column(0).into_owned(), 0.0),
        down: v4(m.column(1).into_owned(), 0.0),
        fwd: v4(m.column(2).into_owned(), 0.0),
        intr: [k.fx, k.fy, k.cx, k.cy],
        car_roads: [car_roads[0], car_roads[1], 0.0, 0.0],
    }
}

/// Fill `list` with the culled draws of one view, in drawing order: car body, distractor
/// bodies, props and roofs, facades, ground, car shadow, distractor shadows, sky. Visible
/// neighbouring chunks are merged. `slots`: the uniform slots of the view's target car
/// (also bound for the scene) and of its first distractor (the others follow it).
#[allow(clippy::too_many_arguments)] // plain data in, one list out
fn draw_list(
    chunks: &[Chunk],
    car_ranges: &[CarRanges],
    sky_range: (u32, u32),
    extent: [f32; 4],
    v: &View,
    k: &CameraIntrinsics,
    cull: bool,
    slots: (u32, u32),
    list: &mut Vec<Draw>,
) {
    let planes = frustum_planes(v, k);
    list.clear();
    let me = slots.0;
    let car = (!cull || car_visible(&planes, v.car_model, &v.world_from_car))
        .then_some(car_ranges[v.car_model]);
    if let Some(c) = car {
        list.push((Group::Generic, c.body.0, c.body.1, me));
    }
    // Distractors: (slot, ranges) of the visible ones, without allocating.
    let others = v
        .others
        .as_slice()
        .iter()
        .zip(slots.1..)
        .filter(|(o, _)| !cull || car_visible(&planes, o.car_model, &o.world_from_car))
        .map(|(o, s)| (s, car_ranges[o.car_model]));
    for (s, c) in others.clone() {
        list.push((Group::Generic, c.body.0, c.body.1, s));
    }
    for (g, group) in [Group::Generic, Group::Facade, Group::Ground]
        .into_iter()
        .enumerate()
    {
        let start = list.len();
        for c in chunks {
            let (first, count) = c.ranges[g];
            if count == 0 || (cull && !aabb_visible(&planes, c.center, c.half)) {
                continue;
            }
            let merged = list.len() > start && list.last().is_some_and(|l| l.1 + l.2 == first);
            match list.last_mut() {
                Some(last) if merged => last.2 += count,
                _ => list.push((group, first, count, me)),
            }
        }
    }
    if let Some(c) = car {
        list.push((Group::Shadow, c.shadow.0, c.shadow.1, me));
    }
    for (s, c) in others {
        list.push((Group::Shadow, c.shadow.0, c.shadow.1, s));
    }
    if !cull || sky_visible(v, k, extent) {
        list.push((Group::Sky, sky_range.0, sky_range.1, me));
    }
}

/// World-space frustum planes (n, d), inside where n.p + d >= 0 (4 sides, near, far).
fn frustum_planes(v: &View, k: &CameraIntrinsics) -> [[f32; 4]; 6] {
    let (w, h) = (k.width as f32, k.height as f32);
    let cam = [
        ([k.fx, 0.0, k.cx], 0.0),
        ([-k.fx, 0.0, w - k.cx], 0.0),
        ([0.0, k.fy, k.cy], 0.0),
        ([0.0, -k.fy, h - k.cy], 0.0),
        ([0.0, 0.0, 1.0], -k.near),
        ([0.0, 0.0, -1.0], k.far),
    ];
    let r = v.world_from_camera.rotation;
    let t = v.world_from_camera.translation.vector;
    let mut out = [[0.0; 4]; 6];
    for (o, (n, d)) in out.iter_mut().zip(cam) {
        let nw = r * Vector3::new(n[0], n[1], n[2]);
        *o = [nw.x, nw.y, nw.z, d - nw.dot(&t)];
    }
    out
}

fn aabb_visible(planes: &[[f32; 4]; 6], c: [f32; 3], e: [f32; 3]) -> bool {
    planes.iter().all(|p| {
        let dist = p[0] * c[0] + p[1] * c[1] + p[2] * c[2] + p[3];
        let reach = p[0].abs() * e[0] + p[1].abs() * e[1] + p[2].abs() * e[2];
        dist + reach >= 0.0
    })
}

fn car_visible(planes: &[[f32; 4]; 6], model: usize, world_from_car: &Isometry3<f32>) -> bool {
    let corners = car_models()[model].bbox_corners();
    let shadow_margin = 0.3;
    planes.iter().all(|p| {
        corners.iter().any(|c| {
            let q = world_from_car * Point3::new(c[0], c[1], c[2]);
            p[0] * q.x + p[1] * q.y + p[2] * q.z + p[3] >= -shadow_margin
        })
    })
}

/// Whether the sky can show: some image corner ray points above the horizon, or dips so
/// little that it meets the ground beyond what is drawn (the far ground ends GROUND_FAR
/// outside the city `extent`, and the far plane clips). Otherwise the ground fills the
/// background and the sky triangle is skipped.
fn sky_visible(v: &View, k: &CameraIntrinsics, extent: [f32; 4]) -> bool {
    let r = v.world_from_camera.rotation;
    let t = v.world_from_camera.translation.vector;
    let (w, h) = (k.width as f32, k.height as f32);
    // Horizontal distance from the camera to the city's ground box.
    let ox = (extent[0] - t.x).max(t.x - extent[2]).max(0.0);
    let oy = (extent[1] - t.y).max(t.y - extent[3]).max(0.0);
    let reach = 0.5 * k.far.min(GROUND_FAR - (ox * ox + oy * oy).sqrt());
    if reach <= 0.0 || t.z <= 0.0 {
        return true;
    }
    [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .any(|&(u, vv)| {
            let d = r * Vector3::new((u - k.cx) / k.fx, (vv - k.cy) / k.fy, 1.0);
            d.z / (d.x * d.x + d.y * d.y).sqrt().max(1e-6) > -(t.z + 1.0) / reach
        })
}

// ---------------------------------------------------------------- scene geometry

/// How far the flat ground extends beyond the city.
const GROUND_FAR: f32 = 3000.0;

fn scene_uniform(city: &City) -> SceneUniform {
    let mut u = SceneUniform::zeroed();
    let rp = &city.roads.params;
    u.road = [rp.half_width(), rp.lane_width, rp.sidewalk_width, 3.0];
    let (xs, ys) = (&city.roads.xs, &city.roads.ys);
    u.ext = [xs[0], ys[0], xs[xs.len() - 1], ys[ys.len() - 1]];
    let sun = Vector3::new(0.45, 0.3, 0.84).normalize();
    u.sun = [sun.x, sun.y, sun.z, rp.lanes_per_direction as f32];
    u
}

/// The value in `lines` (non-empty) nearest to `x`.
fn nearest(lines: &[f32], x: f32) -> f32 {
    lines.iter().copied().fold(lines[0], |best, c| {
        if (x - c).abs() < (x - best).abs() {
            c
        } else {
            best
        }
    })
}

fn small_hash(i: u64) -> f32 {
    let mut x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 29;
    (x >> 40) as f32 / (1u64 << 24) as f32
}

fn building_mesh(m: &mut Mesh, b: &crate::city::Building, idx: usize) {
    let facade = Paint::new(b.color, mat::FACADE | (b.style << mat::STYLE_SHIFT));
    let roof = Paint::new([0.36, 0.36, 0.38], mat::ROOF);
    m.aabox(b.min, b.max, facade, roof, false);
    // A rooftop box (stair housing / plant room) on most buildings.
    let (sx, sy) = (b.max[0] - b.min[0], b.max[1] - b.min[1]);
    if sx > 8.0 && sy > 8.0 && small_hash(idx as u64) < 0.7 {
        let (fx, fy) = (
            small_hash(idx as u64 * 3 + 1),
            small_hash(idx as u64 * 7 + 2),
        );
        let (w, d) = (2.5 + 2.0 * fx, 2.5 + 2.0 * fy);
        let x0 = b.min[0] + 1.0 + (sx - w - 2.0) * fy;
        let y0 = b.min[1] + 1.0 + (sy - d - 2.0) * fx;
        let hut = Paint::new([0.55, 0.55, 0.53], mat::PAINT);
        m.aabox(
            [x0, y0, b.max[2]],
            [x0 + w, y0 + d, b.max[2] + 2.2],
            hut,
            roof,
            false,
        );
    }
}

fn prop_mesh(m: &mut Mesh, p: &crate::city::Prop, idx: usize) {
    use prop_dims::*;
    let [x, y, _] = p.position;
    let (s, c) = p.heading.sin_cos();
    let pole = Paint::new([0.22, 0.23, 0.25], mat::PAINT);
    match p.kind {
        PropKind::Tree => {
            let bark = Paint::new([0.33, 0.23, 0.15], mat::BARK);
            m.oriented_box([x, y], p.heading, 0.35, 0.35, [0.0, TREE_TRUNK + 0.4], bark);
            let g = small_hash(idx as u64);
            let leaf = Paint::new([0.16 + 0.1 * g, 0.36 + 0.12 * g, 0.12], mat::FOLIAGE);
            let ring = |r: f32, z: f32| -> Vec<[f32; 3]> {
                (0..6)
                    .map(|k| {
                        let a = p.heading + k as f32 * std::f32::consts::TAU / 6.0;
                        [x + r * a.cos(), y + r * a.sin(), z]
                    })
                    .collect()
            };
            let zm = TREE_TRUNK + 0.45 * (TREE_HEIGHT - TREE_TRUNK);
            m.loft(
                &ring(0.5 * TREE_CROWN, TREE_TRUNK),
                &ring(TREE_CROWN, zm),
                &[leaf],
                None,
                Some(leaf),
            );
            m.loft(
                &ring(TREE_CROWN, zm),
                &ring(0.25 * TREE_CROWN, TREE_HEIGHT),
                &[leaf],
                Some(leaf),
                None,
            );
        }
        PropKind::StreetLamp => {
            pole_and_arm(m, p, [0.2, LAMP_HEIGHT], [LAMP_ARM, 0.12, 0.12], pole);
            let (hx, hy) = (x + c * LAMP_ARM, y + s * LAMP_ARM);
            let lamp = Paint::new([1.0, 0.96, 0.82], mat::LIGHT);
            m.oriented_box(
                [hx, hy],
                p.heading,
                0.7,
                0.32,
                [LAMP_HEIGHT - 0.3, LAMP_HEIGHT - 0.1],
                lamp,
            );
            m.oriented_box(
                [hx, hy],
                p.heading,
                0.75,
                0.36,
                [LAMP_HEIGHT - 0.1, LAMP_HEIGHT + 0.05],
                pole,
            );
        }
        PropKind::TrafficLight => {
            pole_and_arm(m, p, [0.26, SIGNAL_HEIGHT], [SIGNAL_ARM, 0.16, 0.2], pole);
            // Signal head near the arm's end, lenses facing the approaching traffic
            // (direction heading + 90 degrees).
            let (hx, hy) = (x + c * (SIGNAL_ARM - 0.6), y + s * (SIGNAL_ARM - 0.6));
            let housing = Paint::new([0.12, 0.12, 0.1], mat::PAINT);
            let (z0, z1) = (SIGNAL_HEIGHT - 1.25, SIGNAL_HEIGHT - 0.2);
            m.oriented_box([hx, hy], p.heading, 0.4, 0.35, [z0, z1], housing);
            let (fx, fy) = (-s, c);
            let lenses = [[0.9, 0.08, 0.05], [0.45, 0.32, 0.05], [0.08, 0.4, 0.12]];
            for (k, col) in lenses.iter().enumerate() {
                let zc = z1 - 0.18 - 0.33 * k as f32;
                let (lx, ly) = (hx + fx * 0.2, hy + fy * 0.2);
                m.oriented_box(
                    [lx, ly],
                    p.heading,
                    0.22,
                    0.06,
                    [zc - 0.11, zc + 0.11],
                    Paint::new(*col, mat::LIGHT),
                );
            }
        }
    }
}

/// A uniform-buffer binding both shader stages read, `size` bytes per binding.
fn uniform_layout_entry(
    binding: u32,
    has_dynamic_offset: bool,
    size: usize,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset,
            min_binding_size: wgpu::BufferSize::new(size as u64),
        },
        count: None,
    }
}

/// A square pole at the prop's foot, `pole` = (side, height), and an arm along its heading
/// from the pole's axis out to `arm[0]`, `arm[1]` wide and `arm[2]` thick, flush with the
/// pole's top.
fn pole_and_arm(m: &mut Mesh, p: &crate::city::Prop, pole: [f32; 2], arm: [f32; 3], paint: Paint) {
    let [x, y, _] = p.position;
    let (s, c) = p.heading.sin_cos();
    let [side, height] = pole;
    m.oriented_box([x, y], p.heading, side, side, [0.0, height], paint);
    let (ax, ay) = (x + c * 0.5 * arm[0], y + s * 0.5 * arm[0]);
    m.oriented_box(
        [ax, ay],
        p.heading,
        arm[0],
        arm[1],
        [height - arm[2], height],
        paint,
    );
}

/// Cell boundaries along one axis: cut at the midlines between consecutive roads (so every
/// cell has one nearest road line) and subdivided to at most `CHUNK_SIZE`. Returns the
/// boundaries and, per cell, its nearest road line.
fn cell_edges(lines: &[f32], lo: f32, hi: f32) -> (Vec<f32>, Vec<f32>) {
    let mut cuts = vec![lo];
    let mut road = Vec::new();
    for (k, &c) in lines.iter().enumerate() {
        let end = if k + 1 < lines.len() {
            0.5 * (c + lines[k + 1])
        } else {
            hi
        };
        let start = *cuts.last().unwrap_or(&lo);
        let pieces = ((end - start) / CHUNK_SIZE).ceil().max(1.0) as usize;
        for p in 1..=pieces {
            cuts.push(start + (end - start) * p as f32 / pieces as f32);
            road.push(c);
        }
    }
    (cuts, road)
}

/// All geometry in one vertex/index buffer: static chunks (group-major: for each pipeline
/// group, every chunk's triangles of that group in row-major chunk order, so visible
/// neighbours merge into one draw), then the car models, then the sky triangle.
fn build_scene(city: &City) -> (Mesh, Vec<Chunk>, Vec<CarRanges>, (u32, u32)) {
    let [x0, y0, x1, y1] = city.extent();
    let (ex, rx) = cell_edges(&city.roads.xs, x0, x1);
    let (ey, ry) = cell_edges(&city.roads.ys, y0, y1);
    let (nx, ny) = (rx.len(), ry.len());
    let cell_of = |x: f32, y: f32| -> usize {
        let i = ex
            .partition_point(|&e| e <= x)
            .saturating_sub(1)
            .min(nx - 1);
        let j = ey
            .partition_point(|&e| e <= y)
            .saturating_sub(1)
            .min(ny - 1);
        i + nx * j
    };
    let mut cells: Vec<Mesh> = vec![Mesh::default(); nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            // The ground shader reads the cell's nearest road lines from the colour.
            let paint = Paint::new([rx[i], ry[j], 0.0], mat::GROUND);
            cells[i + nx * j].ground_quad([ex[i], ey[j]], [ex[i + 1], ey[j + 1]], 0.0, paint);
        }
    }
    for (k, b) in city.buildings.iter().enumerate() {
        building_mesh(
            &mut cells[cell_of(0.5 * (b.min[0] + b.max[0]), 0.5 * (b.min[1] + b.max[1]))],
            b,
            k,
        );
    }
    let grass = Paint::new([0.25, 0.45, 0.18], mat::GRASS);
    for p in &city.parks {
        cells[cell_of(0.5 * (p.min[0] + p.max[0]), 0.5 * (p.min[1] + p.max[1]))]
            .ground_quad(p.min, p.max, 0.02, grass);
    }
    for (k, p) in city.props.iter().enumerate() {
        prop_mesh(&mut cells[cell_of(p.position[0], p.position[1])], p, k);
    }
    // Far ground: four quads around the city (no overlap with the cells); no roads there.
    let g = GROUND_FAR;
    let (xa, xb) = (city.roads.xs[0], city.roads.xs[city.roads.xs.len() - 1]);
    let (ya, yb) = (city.roads.ys[0], city.roads.ys[city.roads.ys.len() - 1]);
    for (lo, hi, r) in [
        ([x0 - g, y0 - g], [x1 + g, y0], [xa, ya]),
        ([x0 - g, y1], [x1 + g, y1 + g], [xb, yb]),
        ([x0 - g, y0], [x0, y1], [xa, ya]),
        ([x1, y0], [x1 + g, y1], [xb, yb]),
    ] {
        let mut m = Mesh::default();
        m.ground_quad(lo, hi, 0.0, Paint::new([r[0], r[1], 0.0], mat::GROUND));
        cells.push(m);
    }

    let mut all = Mesh::default();
    let mut chunks = Vec::with_capacity(cells.len());
    let mut bases = Vec::with_capacity(cells.len());
    for m in &cells {
        bases.push(all.vertices.len() as u32);
        all.vertices.extend_from_slice(&m.vertices);
        let (lo, hi) = m.bounds(|_| true).unwrap_or(([0.0; 3], [0.0; 3]));
        chunks.push(Chunk {
            ranges: [(0, 0); GROUPS],
            center: [
                0.5 * (lo[0] + hi[0]),
                0.5 * (lo[1] + hi[1]),
                0.5 * (lo[2] + hi[2]),
            ],
            half: [
                0.5 * (hi[0] - lo[0]) + 0.01,
                0.5 * (hi[1] - lo[1]) + 0.01,
                0.5 * (hi[2] - lo[2]) + 0.01,
            ],
        });
    }
    for g in 0..GROUPS {
        for (c, m) in cells.iter().enumerate() {
            let first = all.indices.len() as u32;
            for t in m.indices.chunks_exact(3) {
                if group_of(m.vertices[t[0] as usize].material) as usize == g {
                    all.indices.extend(t.iter().map(|i| i + bases[c]));
                }
            }
            chunks[c].ranges[g] = (first, all.indices.len() as u32 - first);
        }
    }
    let mut car_ranges = Vec::new();
    for m in car_meshes() {
        let base = all.vertices.len() as u32;
        all.vertices.extend_from_slice(&m.vertices);
        let mut r = [(0u32, 0u32); 2];
        for (slot, shadow) in [(0usize, false), (1, true)] {
            let first = all.indices.len() as u32;
            for t in m.indices.chunks_exact(3) {
                if (group_of(m.vertices[t[0] as usize].material) == Group::Shadow) == shadow {
                    all.indices.extend(t.iter().map(|i| i + base));
                }
            }
            r[slot] = (first, all.indices.len() as u32 - first);
        }
        car_ranges.push(CarRanges {
            body: r[0],
            shadow: r[1],
        });
    }
    let first = all.indices.len() as u32;
    let base = all.vertices.len() as u32;
    for p in [[-1.0, -1.0], [3.0, -1.0], [-1.0, 3.0]] {
        all.vertices.push(Vertex {
            pos: [p[0], p[1], 0.0],
            normal: [0.0, 0.0, 1.0],
            color: [0.0; 3],
            material: mat::SKY,
        });
    }
    all.indices.extend_from_slice(&[base, base + 1, base + 2]);
    (all, chunks, car_ranges, (first, 3))
}

#[cfg(test)]
mod tests;
