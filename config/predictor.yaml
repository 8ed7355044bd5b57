# Parameters of the eqdrive_predictor node:
#   ros2 run eqdrive_ros predictor --ros-args --params-file $(ros2 pkg prefix eqdrive_ros)/share/eqdrive_ros/config/predictor.yaml
# "/**/eqdrive_predictor" matches the node in any namespace. All parameters are read-only
# (restart the node to change them); out-of-range values stop the node with a message
# (managed: true: make configure fail, the node stays unconfigured and says why).
/**/eqdrive_predictor:
  ros__parameters:
    model_path: ""               # "" = the shipped share/eqdrive_ros/models/eqdrive_av1.pt
    short_history_below_steps: 20  # agents seen at fewer past steps: the short-history model (0 = off) [0, 200]
    short_history_model_path: ""   # "" = the shipped models/eqdrive_av1_short.pt (only beside the shipped model_path)
    short_history_parallel: true   # both models' rows at once, balanced over max(model_split, 2) threads
    model_split: 2               # the main model's agents as N parts on N threads at once (1 = one forward) [1, 8]
    frame_id: map                # the fixed frame; inputs in any other frame are dropped
    rate_hz: 10.0                # prediction cycles per second [0.1, 50]
    history_steps: 20            # 0.1 s steps of history; must match the model (20)
    track_timeout_s: 2.0         # forget tracks unseen this long [0.1, 60]
    seen_within_ms: 90.0         # seen at t0: newest observation at most this old, extrapolated to t0 [0, 99]
    max_tracks: 512              # bounded memory: more ids evict the least recently seen
    max_agents: 128              # agents predicted by the model per cycle (nearest the ego first, else most recently
                                 # seen); the rest get a recent model forecast marked "prev" or constant velocity "cv"
    cycle_budget_ms: 60.0        # the whole cycle's time: fewer agents by the model (the rest "prev"/"cv") when the
                                 # measured fixed part + their cost exceeds it (~0.6 of the period); 0 = off [0, 1000]
    reuse_max_age_s: 2.0         # over the cap: half the model's slots rotate; left out = model forecast <= this old ("prev")
    lane_search_radius_m: 20.0   # lanes farther than this from an agent are never its candidates
    input_settle_ms: 20.0        # wait for an incomplete step's burst (longer while its messages keep coming, up to a step)
    input_quiet_ms: 10.0         # a burst goes on while its messages come closer than this; 0 = cut at input_settle_ms
    cycle_on_input: true         # predict a step as soon as its burst is complete (else: at the next timer tick)
    backend: onnx                # onnx (ONNX Runtime, measured faster in the node; a new model's or release's first start exports it, ~30 s, cached) | torch
    torch_threads: 1             # 0 = torch's default; 1 leaves a core to the tracker and planner
    gc_freeze: true              # start-up objects out of the collector's full collections (their pauses: /diagnostics)
    managed: false               # true = lifecycle node: starts unconfigured, `ros2 lifecycle set` configures/activates
    use_sim_time: false          # true when replaying bags that publish /clock
