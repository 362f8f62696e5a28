# Consumer goods, like the paper's everyday set: boxes, bottles, cans, clamshells and pouches, mostly
# diffuse (printed cardboard, opaque plastic), with a few shiny cans and clear clamshells.
# Format: see sim_drivers/items.py. Sizes are full extents in metres, masses in kg.
items:
  - name: cereal_box
    shape: box
    size: [[0.12, 0.18], [0.08, 0.12], [0.04, 0.06]]
    mass: [0.25, 0.5]
    colours: [[0.85, 0.55, 0.15], [0.75, 0.15, 0.15], [0.2, 0.45, 0.75]]
    texture: {kind: stripes, colour: [0.95, 0.95, 0.9], scale: 0.025}
    optical: diffuse
    suction: {seal_prob: 0.95}
    weight: 2.0
  - name: snack_box
    shape: box
    size: [[0.06, 0.10], [0.06, 0.10], [0.03, 0.05]]
    mass: [0.08, 0.25]
    colours: [[0.9, 0.85, 0.2], [0.3, 0.7, 0.35], [0.6, 0.3, 0.6]]
    texture: {kind: checker, colour: [0.15, 0.15, 0.15], scale: 0.02}
    optical: diffuse
    suction: {seal_prob: 0.95}
    weight: 2.0
  - name: shampoo_bottle
    shape: bottle
    radius: [0.025, 0.035]
    height: [0.13, 0.19]
    mass: [0.2, 0.4]
    colours: [[0.95, 0.95, 0.95], [0.3, 0.6, 0.85], [0.9, 0.5, 0.7]]
    texture: {kind: label, colour: [0.2, 0.2, 0.5], scale: 0.04}
    optical: diffuse
    suction: {seal_prob: 0.85}
    weight: 1.5
  - name: soup_can
    shape: cylinder
    radius: [0.037, 0.042]
    height: [0.08, 0.11]
    mass: [0.3, 0.45]
    colours: [[0.8, 0.1, 0.1], [0.95, 0.9, 0.8]]
    texture: {kind: label, colour: [0.95, 0.95, 0.95], scale: 0.05}
    optical: diffuse
    suction: {seal_prob: 0.9}
    weight: 1.0
  - name: soda_can
    shape: cylinder
    radius: [0.032, 0.034]
    height: [0.115, 0.123]
    mass: [0.1, 0.37]
    colours: [[0.75, 0.75, 0.78], [0.7, 0.1, 0.1]]
    optical: shiny
    suction: {seal_prob: 0.9}
    weight: 0.8
  - name: clamshell
    shape: clamshell
    size: [[0.10, 0.16], [0.08, 0.12], [0.04, 0.06]]
    mass: [0.1, 0.3]
    colours: [[0.85, 0.9, 0.95]]
    alpha: 0.4
    optical: transparent
    suction: {seal_prob: 0.85}
    weight: 0.5
  - name: pouch
    shape: ellipsoid
    size: [[0.10, 0.16], [0.08, 0.12], [0.025, 0.04]]
    mass: [0.1, 0.3]
    colours: [[0.5, 0.35, 0.2], [0.2, 0.5, 0.3], [0.85, 0.8, 0.6]]
    optical: diffuse
    suction: {seal_prob: 0.75, leak: 0.3}  # porous paper/fabric: the vacuum often stays below the seal threshold
    weight: 1.5
  - name: toy_ball
    shape: sphere
    radius: [0.03, 0.045]
    mass: [0.05, 0.15]
    colours: [[0.9, 0.3, 0.1], [0.2, 0.4, 0.9]]
    optical: diffuse
    suction: {seal_prob: 0.6}
    weight: 0.5
