# Strain-aware guidance for one frame of the shoulder-strain pipeline (`pipeline live --guide
# advise` or `wrench`), published on /<robot_name>/strain_guidance.
#
# A research tool, not a certified safety function: a node that acts on this message makes its
# own safety case. The thresholds are the patient's safety profile's (the session file's [safety]).

# stamp: the joint sample this estimate is of, on the robot's clock. frame_id: the frame of
# restoring_force, the robot's base (<robot_name>_link_0).
std_msgs/Header header

# From the joint sample's arrival to this message, ms. An estimate older than the profile's
# max_estimate_age_ms sends no force.
float64 estimate_age_ms

uint8 ZONE_SAFE = 0
uint8 ZONE_WARNING = 1
uint8 ZONE_OVER = 2

# One entry per rotator-cuff element, in the order of `elements`: Infraspinatus_I,
# Infraspinatus_S, Subscapularis_S, Subscapularis_M, Subscapularis_I, Supraspinatus_P,
# Supraspinatus_A, TeresMinor.
string[] elements
float64[] strain_pct
float64[] threshold_pct
# threshold minus strain, percentage points; negative when over
float64[] margin_pp
# ZONE_SAFE, ZONE_WARNING (within the warning margin, or reached within the horizon), ZONE_OVER
uint8[] zone
# at the current velocity: 0 when over, NaN when not reached within the horizon
float64[] time_to_threshold_s

# The way back on the active strain map at the current axial rotation: the nearest pose on the
# threshold contour (plane of elevation and elevation, deg), its distance and the unit direction
# back in the map's plane. NaN when the map has no contour (all safe, or all over).
float64 way_back_plane_of_elevation_deg
float64 way_back_elevation_deg
float64 way_back_distance_deg
float64 way_back_direction_plane_of_elevation
float64 way_back_direction_elevation
# 0 when every element is safe, rising to 1 at a threshold (by margin or by time)
float64 danger_level

# The restoring force at the elbow, N, in header.frame_id (bounded by the profile's max_force_n,
# ramped); zero when safe.
geometry_msgs/Vector3 restoring_force
# True when this cycle's LBRWrenchCommand carried this force (--guide wrench, a fresh estimate).
bool force_commanded
