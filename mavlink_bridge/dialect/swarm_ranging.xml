<?xml version="1.0"?>
<!--
  swarm_ranging: the MAVLink 2 dialect between the simulated UAV swarm (its relay)
  and the swarmloc ground station.

  Message ids 61000-61010: no public dialect shipped with pymavlink uses 61000-61999
  (the highest ones in use are 60000-60047, storm32; 52000 is csAirLink).

  UAV ids are uint16 payload fields, independent of the MAVLink system id, so a swarm
  may have up to 65535 members (id 65535 is reserved as "no UAV").

  Every custom payload is at most 254 bytes (limit 255), so a signed packet is at most
  10 (header) + 254 + 2 (CRC) + 13 (signature) = 279 bytes.

  Ranges are one-way pseudo-ranges: without a common clock (issue 15) a range is the
  distance plus c (offset_rx - offset_tx), negative or far beyond the distance (1 us =
  300 m). SWARM_RANGE_REPORT therefore counts its ranges from a signed per-message range_base
  (an extension, trimmed at 0) and SWARM_RANGE_COMPACT_BASED is the compact report with one; SWARM_CLOCK_TRUTH_SIM_ONLY carries the true clocks (simulation only) and
  SWARM_CLOCK_ESTIMATE the station's estimate back to the swarm (its shared time base).
  SWARM_RANGE_COMPACT_CLOCKED is the compact report of a receiver that removed the
  clocks' predicted term with such an estimate before coding (the residual is the
  distance to the estimate's error: ns, not us), naming the estimate it used.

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
      <field type="uint32_t[24]" name="range" units="mm">One-way (pseudo-)range above range_base, quantized to 1 mm (round to nearest). 4294967295 (UINT32_MAX): link heard but no valid range (missing). A range_base + range outside -1e9 .. 1e9 (+-1000 km), other than UINT32_MAX, is invalid.</field>
      <field type="int16_t[24]" name="doppler" units="Hz">Doppler shift, quantized to 1 Hz. -32768 (INT16_MIN): unknown. +32767 / -32767: out of range (|Doppler| &gt;= 32766.5 Hz).</field>
      <field type="int8_t[24]" name="snr">Post-detection SNR in steps of 0.5 dB (value 2 = 1 dB). -128 (INT8_MIN): unknown. +127 / -127: out of range (|SNR| &gt;= 63.25 dB).</field>
      <field type="uint8_t[24]" name="quality">Quality flags of each link, set by the producer and passed through unchanged (0 = none).</field>
      <extensions/>
      <field type="int32_t" name="range_base" units="mm">Base of this message's ranges: link k's one-way (pseudo-)range is range_base + range[k] mm. 0 (trimmed off the wire, so a message without it is unchanged) whenever every range of the message is &gt;= 0; else the floor of its smallest range in mm. A receiver's clock offset makes a one-way pseudo-range negative or far beyond the true range (1 us = 300 m). Must lie in -1e9 .. 1e9, and so must every range_base + range[k] (other than the missing code).</field>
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

    <message id="61007" name="SWARM_CLOCK_TRUTH_SIM_ONLY">
      <description>SIMULATION ONLY. The true clocks of up to 17 nodes (UAVs, then beacons) at the start of round "round" (its SWARM_ROUND_END sim_time), for scoring the ground station's clock estimate; never used for estimation. Node k reads t + offset_k + skew_k (t - sim_time) near the round. Sent only when the clocks are not ideal; a round's clock truth is split over chunks 0, 1, ... (numbered apart from SWARM_TRUTH_SIM_ONLY's) and counted in SWARM_ROUND_END.truth_sent with the other truth.</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="chunk">Index of this message among the clock truth messages of this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid nodes in the arrays below (1 .. 17).</field>
      <field type="uint16_t[17]" name="ids">Node ids (unique within the message).</field>
      <field type="int64_t[17]" name="offset" units="ps">Clock offset: the node's clock minus true time, in picoseconds (round to nearest). Must lie within +-1e12 ps (1 s).</field>
      <field type="float[17]" name="skew">Clock skew (fractional frequency error) in ppm (float32: 1e-7 relative).</field>
    </message>
    <message id="61008" name="SWARM_CLOCK_ESTIMATE">
      <description>Ground station to swarm (the uplink): the station's estimate of the clocks of up to 10 nodes at time time_usec, from the two-way ranges: the swarm's shared time base as a by-product of localization. Only differences between nodes are observable: the estimate is held at mean zero over the nodes the round measured, and so are its standard deviations. A node's shared time is its own clock minus offset - skew (t - time_usec). A round's estimates are split over chunks 0, 1, ...; each chunk stands alone. Signed with the link's key like SWARM_NAV_ESTIMATE.</description>
      <field type="uint64_t" name="time_usec" units="us">Swarm clock time of the estimate: the sim_time of round "round" (SWARM_ROUND_END).</field>
      <field type="uint32_t" name="round">Polling round the estimate was made from.</field>
      <field type="uint16_t" name="chunk">Index of this message among the round's clock estimate messages (0-based).</field>
      <field type="uint8_t" name="count">Number of valid nodes in the arrays below (1 .. 10).</field>
      <field type="uint16_t[10]" name="ids">Node ids (unique within the message).</field>
      <field type="int64_t[10]" name="offset" units="ps">Estimated clock offset (the node's clock minus the shared time), picoseconds (round to nearest). Must lie within +-1e12 ps.</field>
      <field type="float[10]" name="offset_std" units="s">Standard deviation of the offset (in the mean-zero gauge). NaN: unknown.</field>
      <field type="float[10]" name="skew">Estimated clock skew (fractional frequency error), ppm.</field>
      <field type="float[10]" name="skew_std">Standard deviation of the skew, ppm. NaN: unknown.</field>
    </message>
    <message id="61009" name="SWARM_RANGE_COMPACT_BASED">
      <description>Relay to ground station: SWARM_RANGE_COMPACT with its ranges counted from a signed base, for one-way pseudo-ranges (issue 15: without a common clock a range is the distance plus c (offset_rx - offset_tx), negative or far beyond the distance). Sent instead of SWARM_RANGE_COMPACT for the links of a receiver whose ranges do not all lie in 0 .. 1966 m: the relay sorts them and splits them so that every message's ranges span less than 1966 m above its base. Up to 48 links; chunks numbered with the receiver's SWARM_RANGE_COMPACT chunks (one numbering for both).</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="int32_t" name="range_base" units="mm">Base of this message's ranges: link k's one-way (pseudo-)range is range_base / 1000 + 0.03 code_k m. 0 when the message's ranges all lie in 0 .. 1966 m; else the floor of its smallest range in mm. Must lie in -1e9 .. 1e9, and every decoded range within +-1e6 m.</field>
      <field type="uint16_t" name="rx">Id of the receiving UAV.</field>
      <field type="uint16_t" name="chunk">Index of this message among the compact reports of receiver rx in this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid links in "links" (1 .. 48).</field>
      <field type="uint8_t[240]" name="links">count packed links of 5 bytes each, little-endian, link k at bytes 5k .. 5k+4: tx (uint16: id of the transmitting UAV, != rx, unique within the message); range (uint16 code_k: one-way range above range_base in steps of 0.03 m, round to nearest, so codes 0 .. 65533 span range_base + 0 .. 1965.99 m with an error of at most 0.015 m; 65534: beyond the span, 1966.005 m or more above the base (saturated: the receiver decodes it as missing); 65535: link heard but no valid range (missing)); snr (int8: post-detection SNR in steps of 0.5 dB, as in SWARM_RANGE_REPORT: -128 unknown, +127 / -127 out of range). A byte array rather than three arrays so that MAVLink 2 trims the unused tail: a message of n links has a payload of at most 13 + 5 n bytes.</field>
    </message>
    <message id="61010" name="SWARM_RANGE_COMPACT_CLOCKED">
      <description>Relay to ground station: SWARM_RANGE_COMPACT whose ranges are one-way pseudo-ranges minus the clocks' term predicted from the station's SWARM_CLOCK_ESTIMATE of round (round - clock_age), every node's offset carried with its skew from that estimate's time_usec to this round's start (round times [rounds].period_s): link k's pseudo-range is 0.03 code_k + c (a_rx - a_tx + (skew_rx - skew_tx) t_tx) m, a = offset + skew (t_round - t_estimate), t_tx the transmitter's slot in the round, with the estimate's values as decoded from the wire (issue 15: free-running clocks drift apart by 150 m of pseudo-range a second, which would split SWARM_RANGE_COMPACT_BASED reports; the residual is the distance plus the estimate's error). The station adds back the same prediction. Up to 48 links; chunks numbered with the receiver's other compact reports (one numbering).</description>
      <field type="uint32_t" name="round">Polling round number.</field>
      <field type="uint16_t" name="rx">Id of the receiving UAV.</field>
      <field type="uint16_t" name="chunk">Index of this message among the compact reports of receiver rx in this round (0-based).</field>
      <field type="uint8_t" name="count">Number of valid links in "links" (1 .. 49).</field>
      <field type="uint8_t" name="clock_age">Rounds between the SWARM_CLOCK_ESTIMATE whose prediction was removed and this round (1 .. 255; 0 is invalid: a receiver without an estimate sends SWARM_RANGE_COMPACT or SWARM_RANGE_COMPACT_BASED).</field>
      <field type="uint8_t" name="pairs">The first "pairs" links (0 .. count) are pair links: the pair was measured both ways, and the reverse link (tx hearing rx) rides in this one's last byte instead of the SNR (so it costs no bytes and the station sees the pair's two-way difference, which carries the clocks).</field>
      <field type="uint8_t[240]" name="links">count packed links of 5 bytes each, little-endian, as in SWARM_RANGE_COMPACT: tx (uint16); range (uint16 code_k: the residual in steps of 0.03 m over 0 .. 1965.99 m, 65534 beyond the span (decoded as missing), 65535 missing); then, for the first "pairs" links, back (int8: the reverse link's residual minus this link's in steps of 0.05 m, -127 .. 127, so the reverse is range + 0.05 back; -128 is invalid), else snr (int8, 0.5 dB steps). A message of n links has a payload of at most 11 + 5 n bytes.</field>
    </message>
  </messages>
</mavlink>
