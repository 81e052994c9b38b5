# SMART-tiny (~7.0 M parameters, "7M"; CAT-K config, reference section 3.4).
preset: tiny
hidden_dim: 128
num_heads: 8
head_dim: 16
num_map_layers: 3
num_agent_layers: 6
pl2pl_radius: 10.0
pl2a_radius: 30.0
a2a_radius: 60.0
time_span: 30
