# Adversarial items, like the paper's set that defeats structured light: glassware, clear plastic,
# mirrors and shiny metal. Format: see sim_drivers/items.py.
items:
  - name: glass_tumbler
    shape: cylinder
    radius: [0.035, 0.045]
    height: [0.08, 0.12]
    mass: [0.2, 0.35]
    colours: [[0.85, 0.92, 0.95]]
    alpha: 0.25
    optical: transparent
    suction: {seal_prob: 0.85}
    weight: 1.5
  - name: glass_bottle
    shape: bottle
    radius: [0.03, 0.04]
    height: [0.15, 0.2]
    mass: [0.3, 0.5]
    colours: [[0.8, 0.95, 0.85], [0.9, 0.9, 0.95]]
    alpha: 0.3
    optical: transparent
    suction: {seal_prob: 0.8}
    weight: 1.2
  - name: clear_box
    shape: box
    size: [[0.08, 0.14], [0.08, 0.12], [0.04, 0.07]]
    mass: [0.08, 0.25]
    colours: [[0.9, 0.93, 0.97]]
    alpha: 0.2
    optical: transparent
    suction: {seal_prob: 0.95}
    weight: 1.5
  - name: clear_clamshell
    shape: clamshell
    size: [[0.10, 0.16], [0.08, 0.12], [0.04, 0.06]]
    mass: [0.08, 0.25]
    colours: [[0.9, 0.95, 0.95]]
    alpha: 0.25
    optical: transparent
    suction: {seal_prob: 0.85}
    weight: 1.0
  - name: mirror_tile
    shape: box
    size: [[0.08, 0.13], [0.08, 0.13], [0.006, 0.012]]
    mass: [0.1, 0.25]
    colours: [[0.9, 0.9, 0.92]]
    optical: mirror
    suction: {seal_prob: 0.98}
    weight: 1.5
  - name: chrome_ball
    shape: sphere
    radius: [0.03, 0.045]
    mass: [0.1, 0.3]
    colours: [[0.85, 0.85, 0.88]]
    optical: mirror
    suction: {seal_prob: 0.5}
    weight: 0.6
  - name: steel_tin
    shape: box
    size: [[0.08, 0.12], [0.06, 0.10], [0.03, 0.05]]
    mass: [0.1, 0.3]
    colours: [[0.75, 0.76, 0.8]]
    optical: shiny
    suction: {seal_prob: 0.95}
    weight: 1.0
  - name: metal_can
    shape: cylinder
    radius: [0.032, 0.04]
    height: [0.09, 0.123]
    mass: [0.1, 0.4]
    colours: [[0.78, 0.78, 0.8], [0.85, 0.7, 0.3]]
    optical: shiny
    suction: {seal_prob: 0.9}
    weight: 1.0
  - name: foil_pouch
    shape: ellipsoid
    size: [[0.10, 0.15], [0.08, 0.12], [0.02, 0.035]]
    mass: [0.05, 0.2]
    colours: [[0.8, 0.8, 0.82], [0.75, 0.6, 0.3]]
    optical: shiny
    suction: {seal_prob: 0.8, leak: 0.1}
    weight: 1.0
