# SMART-nano (~1.2 M parameters; CAT-K config, reference section 3.4). The default on CPU.
preset: nano
hidden_dim: 64
num_heads: 4
head_dim: 8
num_map_layers: 2
num_agent_layers: 4
pl2pl_radius: 10.0
pl2a_radius: 20.0
a2a_radius: 20.0
time_span: 20
