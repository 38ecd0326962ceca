# Bag recorder (recorder_node) and the MCAP writer it uses (flapping_flight.bag.writer).
# ROS 2 parameter-file form; the node declares these and the offline tools read them with
# flapping_flight.config. Format: shared/docs/MCAP_ROSBAG2.md. Times in s, sizes in bytes.
recorder_node:
  ros__parameters:
    recorder:
      schema_version: 1
      # What to record: every topic (all_topics: true), else the listed topics plus those matching
      # the regex (Python re.search on the fully qualified name); the exclude regex wins.
      all_topics: true
      topics: ['']                  # fully qualified names; [''] means none listed
      regex: ''                     # '' matches nothing
      exclude_regex: ''             # '' excludes nothing
      include_hidden: false         # also record hidden topics (/_...) and service events
      discovery_period: 0.5         # s, how often the graph is searched for new topics
      # Output: '' makes bags/<prefix>_YYYY_MM_DD-HH_MM_SS(.mcap) under output_dir (rosbag2's
      # naming); a path ending in .mcap is one file, any other path a bag directory.
      output: ''
      output_dir: bags
      prefix: flight
      directory: false              # true: always a rosbag2 bag directory (<dir>/<dir>_0.mcap)
      # Receive path: callbacks append to a bounded queue that a writer thread drains, so
      # chunk compression never blocks reception. A full queue drops (and counts) the message.
      queue_size: 100000            # messages; ~2 s of a 50 kHz stream
      # Keep-last depth of each subscription: the DDS-side buffer while the recorder is not
      # scheduled. bench/bags.py on a loaded 2-core machine: depth 100 lost messages from
      # 13k msg/s, depth 1000 (1 s of a 1 kHz topic) none up to 33-53k msg/s.
      subscription_depth: 1000      # messages
      diagnostics_period: 1.0       # s, /diagnostics status (and quiet-chunk flush) period
      # Stamp gaps: on topics with a nominal rate in interfaces.py and a header stamp first, a
      # stamp step longer than this many periods counts the messages missing in it.
      gap_tolerance: 1.5            # periods; stamps are sample times (sim or sensor clock)
      writer:
        # A chunk is finished and handed to the OS when either limit is reached, which bounds
        # what a killed recorder loses (MCAP_ROSBAG2.md 8: rosbag2 uses 768 KiB, no time bound).
        chunk_size: 786432          # B, the mcap C++ default chunk size
        chunk_max_duration: 0.25    # s of log time per chunk at most (design choice)
        compression: zstd           # zstd | lz4 | none
        split_max_bytes: 0          # B, 0 = never split by size
        split_max_duration: 0.0     # s, 0 = never split by duration

# Bag player (flapping-flight play); the command line overrides these.
player:
  ros__parameters:
    player:
      schema_version: 1
      rate: 1.0                     # -, playback speed factor (1 = recorded timing)
      start_offset: 0.0             # s of bag time skipped at the start
      publish_clock: true           # publish /clock with the bag time (graphs on sim time)
      clock_rate: 500.0             # Hz (wall); one tick of the 500 Hz controller per /clock
      qos_depth: 10                 # messages, keep-last depth of each publisher (rosbag2's)
      start_delay: 0.5              # s (wall) after creating publishers, for DDS discovery
      subscriber_wait: 5.0          # s (wall), then until every publisher has a subscriber
      ack_wait: 2.0                 # s (wall) for the last messages' acknowledgements at the end
      max_lag: 0.002                # s (wall); a message later than this slips the playback
