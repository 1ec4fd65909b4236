"""TRACE: guided trajectory diffusion (config, model, diffusion, guidance, sampler, dataset, train, planner;
its evaluation is `trace_pace_addon.evaluation`). `planner.TracePlanner` plans a CrowdScene in the replanning loop (`trace_pace_addon.loop`)."""
