"""TRACE: guided trajectory diffusion (config, model, diffusion, guidance, sampler, dataset, train, planner,
evaluate). `planner.TracePlanner` plans a CrowdScene in the replanning loop (`trace_pace_addon.loop`)."""
