# A message or event a service refused or could not act on, published on <ns>/faults.
std_msgs/Header header

# Service that raised the fault, e.g. "arm_emulator".
string source

# Key expression of the offending message, if any.
string key

# Machine-readable reason.
string code
string UNDECODABLE=undecodable
string WRONG_JOINT_COUNT=wrong_joint_count
string WRONG_JOINT_NAMES=wrong_joint_names
string NOT_FINITE=not_finite
string OUT_OF_LIMITS=out_of_limits
string STALE_COMMAND=stale_command
string MEASUREMENT_TIMEOUT=measurement_timeout
string STEP_LIMITED=step_limited
string WRONG_TYPE=wrong_type
string BAD_ATTACHMENT=bad_attachment
string SEQUENCE_BACKWARDS=sequence_backwards

# Human-readable explanation, one line.
string reason

# Sequence number of the offending command (-1 if none).
int64 command_seq
