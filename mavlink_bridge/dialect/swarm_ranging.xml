<?xml version="1.0"?>
<!--
  swarm_ranging: the MAVLink 2 dialect between the simulated UAV swarm (its relay)
  and the swarmloc ground station.

  Message ids 61000-61006: no public dialect shipped with pymavlink uses 61000-61999
  (the highest ones in use are 60000-60047, storm32; 52000 is csAirLink).

  UAV ids are uint16 payload fields, independent of the MAVLink system id, so a swarm
  may have up to 65535 members (id 65535 is reserved as "no UAV").

  Every custom payload is at most 254 bytes (limit 255), so a signed packet is at most
  10 (header) + 254 + 2 (CRC) + 13 (signature) = 279 bytes.

  Array fields are used as variable-length lists: "count" says how many leading
  entries are valid; the rest are zero and MAVLink 2 trims trailing zero bytes off
  the wire.
-->
<mavlink>
  <include>common.xml</include>
  <messages>
    <message id="61000" name="SWARM_POLL">
      <description>Ground station to swarm: start polling round "round". Every UAV transmits once, in the order drawn from schedule_seed, with the OTFS parameters given here.</description>
      <field type="uint32_t" name="round">Polling round number, increasing by one per round.</field>
      <field type="uint16_t" name="num_uavs">Number of UAVs L taking part; their ids are 0 .. L-1.</field>
      <field type="uint32_t" name="schedule_seed">Seed of the transmit schedule (the permutation of UAV ids for this round).</field>
      <field type="uint16_t" name="otfs_m">OTFS delay bins M (subcarriers).</field>
      <field type="uint16_t" name="otfs_n">OTFS Doppler bins N (symbols per frame).</field>
      <field type="float" name="delta_f" units="Hz">OTFS subcarrier spacing.</field>
      <field type="double" name="carrier" units="Hz">Carrier frequency.</field>
      <field type="float" name="pilot_snr" units="dB">Pilot signal-to-noise ratio.</field>
      <field type="float" name="data_to_pilot" units="dB">Data-to-pilot power ratio.</field>
    </message>
    <message id="61001" name="SWARM_RANGE_REPORT">
      <description>Relay to ground station: up to 24 links measured by receiver "rx" in round "round". A receiver's links are split over chunks 0, 1, ... Links absent from every chunk were not measured.</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="rx">Id of the receiving UAV.</field>
      <field type="uint16_t" name="chunk">Index of this message among the reports of receiver rx in this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid links in the arrays below (1 .. 24).</field>
      <field type="uint16_t[24]" name="tx">Ids of the transmitting UAVs (each != rx, unique within the message).</field>
      <field type="uint32_t[24]" name="range" units="mm">One-way range, quantized to 1 mm (round to nearest). 4294967295 (UINT32_MAX): link heard but no valid range (missing). Values above 1e9 (1000 km) other than UINT32_MAX are invalid.</field>
      <field type="int16_t[24]" name="doppler" units="Hz">Doppler shift, quantized to 1 Hz. -32768 (INT16_MIN): unknown. +32767 / -32767: out of range (|Doppler| &gt;= 32766.5 Hz).</field>
      <field type="int8_t[24]" name="snr">Post-detection SNR in steps of 0.5 dB (value 2 = 1 dB). -128 (INT8_MIN): unknown. +127 / -127: out of range (|SNR| &gt;= 63.25 dB).</field>
      <field type="uint8_t[24]" name="quality">Quality flags of each link, set by the producer and passed through unchanged (0 = none).</field>
    </message>
    <message id="61002" name="SWARM_ROUND_END">
      <description>Relay to ground station: all reports of round "round" have been sent. The ground station compares the counts with what it received to account for loss.</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="num_uavs">Number of UAVs L in this round.</field>
      <field type="uint32_t" name="reports_sent">Number of range messages sent for this round: SWARM_RANGE_REPORT and SWARM_RANGE_COMPACT together (a round may mix them; each is identified by its kind, rx and chunk).</field>
      <field type="uint32_t" name="links_sent">Total number of links in those messages (of both kinds).</field>
      <field type="uint16_t" name="truth_sent">Number of SWARM_TRUTH_SIM_ONLY messages sent for this round (0 outside simulation).</field>
      <field type="uint64_t" name="sim_time" units="us">Simulation time of the round.</field>
    </message>
    <message id="61003" name="SWARM_TRUTH_SIM_ONLY">
      <description>SIMULATION ONLY. Ground-truth positions and velocities of up to 9 UAVs for scoring; never used for estimation. A round's truth is split over chunks 0, 1, ...</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="chunk">Index of this message among the truth messages of this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid UAVs in the arrays below (1 .. 9).</field>
      <field type="uint64_t" name="sim_time" units="us">Simulation time of the truth sample.</field>
      <field type="uint16_t[9]" name="ids">UAV ids (unique within the message).</field>
      <field type="float[27]" name="position" units="m">Positions, x y z per UAV in the simulation frame (float32, about 0.1 mm at 1 km).</field>
      <field type="float[27]" name="velocity" units="m/s">Velocities, x y z per UAV in the simulation frame.</field>
    </message>
    <message id="61004" name="SWARM_BARO">
      <description>Relay to ground station: barometric altitudes of up to 40 UAVs in round "round", measured at the round's time. Each reading is the altitude above the datum plus an offset common to all UAVs (weather, drift) plus the UAV's own noise; the ground station uses altitude differences. A round's readings are split over chunks 0, 1, ...</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="chunk">Index of this message among the baro messages of this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid UAVs in the arrays below (1 .. 40).</field>
      <field type="uint16_t[40]" name="ids">UAV ids (unique within the message).</field>
      <field type="float[40]" name="altitude" units="m">Barometric altitude, up (float32, about 0.1 mm at 1 km).</field>
    </message>
    <message id="61005" name="SWARM_NAV_ESTIMATE">
      <description>Ground station to swarm (the uplink): the station's tracked NED estimates of up to 7 UAVs at time time_usec, with their covariance and status. Sent only when the station's frame is NED (anchored); a relative station sends none. A round's estimates are split over chunks 0, 1, ...; each chunk stands alone, so a lost chunk loses only its UAVs for that round. Signed with the link's key: the companion forwards only signed, fresh estimates.</description>
      <field type="uint64_t" name="time_usec" units="us">Swarm clock time of the estimates: the sim_time of round "round" (SWARM_ROUND_END).</field>
      <field type="uint32_t" name="round">Polling round the estimates were made from.</field>
      <field type="uint16_t" name="chunk">Index of this message among the round's estimate messages (0-based).</field>
      <field type="uint8_t" name="count">Number of valid UAVs in the arrays below (1 .. 7).</field>
      <field type="uint8_t" name="epoch">Frame epoch: stepped (mod 256) when the station re-anchors its tracks (restart); the companion steps ODOMETRY reset_counter with it.</field>
      <field type="uint16_t[7]" name="ids">UAV ids (unique within the message).</field>
      <field type="int32_t[21]" name="position" units="mm">NED position x y z per UAV, quantized to 1 mm. -2147483648 (INT32_MIN): unknown.</field>
      <field type="int16_t[21]" name="velocity" units="cm/s">NED velocity x y z per UAV, quantized to 1 cm/s. -32768 (INT16_MIN): unknown; +-32767: out of range.</field>
      <field type="uint16_t[21]" name="position_std" units="mm">Standard deviation of x y z per UAV (square root of the covariance's diagonal), rounded up to 1 mm. 65535: unknown or >= 65.535 m.</field>
      <field type="int8_t[21]" name="correlation">Position correlation coefficients xy xz yz per UAV, in steps of 1/127. -128: unknown (0 assumed).</field>
      <field type="uint16_t[7]" name="velocity_std" units="mm/s">Per-axis RMS standard deviation of the velocity, rounded up to 1 mm/s. 65535: unknown or >= 65.535 m/s.</field>
      <field type="uint8_t[7]" name="status">Estimate status per UAV: 0 localized (the track was updated from this round's map), 1 ambiguous (the map could not tell the UAV from a mirror twin; track predicted), 2 coasting (no usable measurement this round; track predicted), 3 lost (no track: position unknown).</field>
    </message>
    <message id="61006" name="SWARM_RANGE_COMPACT">
      <description>Relay to ground station: the compact form of SWARM_RANGE_REPORT, up to 49 links measured by receiver "rx" in round "round", 5 bytes per link, for reporting policies that fit a byte budget. A receiver's links are split over chunks 0, 1, ... (its own chunk numbering, apart from SWARM_RANGE_REPORT's). Links absent from every chunk were not reported. Doppler and the quality flags are not carried.</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="rx">Id of the receiving UAV.</field>
      <field type="uint16_t" name="chunk">Index of this message among the compact reports of receiver rx in this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid links in "links" (1 .. 49).</field>
      <field type="uint8_t[245]" name="links">count packed links of 5 bytes each, little-endian, link k at bytes 5k .. 5k+4: tx (uint16: id of the transmitting UAV, != rx, unique within the message); range (uint16: one-way range in steps of 0.03 m, round to nearest, so codes 0 .. 65533 span 0 .. 1965.99 m with an error of at most 0.015 m; 65534: beyond the span, a range of 1966.005 m or more (saturated: the receiver decodes it as missing); 65535: link heard but no valid range (missing)); snr (int8: post-detection SNR in steps of 0.5 dB, as in SWARM_RANGE_REPORT: -128 unknown, +127 / -127 out of range). A byte array rather than three arrays so that MAVLink 2 trims the unused tail: a message of n links has a payload of at most 9 + 5 n bytes.</field>
    </message>
  </messages>
</mavlink>
