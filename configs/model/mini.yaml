# SMART-mini (~3.4 M parameters; CAT-K config, reference section 3.4).
preset: mini
hidden_dim: 128
num_heads: 4
head_dim: 8
num_map_layers: 2
num_agent_layers: 4
pl2pl_radius: 10.0
pl2a_radius: 30.0
a2a_radius: 60.0
time_span: 30
