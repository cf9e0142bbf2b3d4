# `loctool localize --method topological`: Markov localization over a topological map (Dervish).
# Units in brackets. `loctool config show STAGE` prints the same with every section.
topological:
  perception_table: [[0.7, 0.4, 0.05, 0.001, 0.3], [0.3, 0.6, 0.0, 0.0, 0.05], [0.0, 0.0, 0.9, 0.1, 0.15], [0.0, 0.0, 0.001, 0.9, 0.5]]  # p(percept | type): rows nothing, closed_door, open_door, open_hallway; columns wall, closed_door, open_door, open_hallway, foyer (the chapter's table)
  percept_topic: null  # read the percepts from this std_msgs/String topic ('left,right', e.g. 'open_door,nothing') instead of detecting them in the laser scans
  window: 0.45  # half length along the robot of the side strip a percept is read from [m]
  reference: [0.8, 3.0]  # the wall's lateral distance is the median over this range along the robot [m]
  recess_min: 0.05  # a side set back at least this much is a closed door [m]
  opening_min: 0.4  # ... at least this much, an opening [m]
  hallway_width: 1.5  # openings at least this wide are hallways, narrower ones open doors [m]
  min_scans: 3  # a percept must hold for this many consecutive scans
  merge_distance: 0.6  # left and right percepts this close along the path are one node [m]
  sigma_distance: [0.3, 0.05]  # odometry distance between nodes: std = a + b × distance [m, -]
