/*
 * piezohil wire protocol version 2, C99, no dependencies (stdint.h, stddef.h, string.h only).
 *
 * Frame-level encode/decode of every payload (classic CAN, CAN FD and serial carry the same payloads),
 * scaling with saturation (double, and integer-only for FPU-less targets), reassembly of channel
 * sets, STATUS pages and HANDSHAKE pages, role and node filtering, and the serial framing (COBS +
 * CRC-32, 0x00 delimited). All multi-byte fields are little-endian. See ../README.md for the layouts.
 * Tested against the Python definitions (firmware_protocol/layout.py) with vectors the Python side
 * writes (firmware_protocol/cvectors.py), built with -std=c99 -Wall -Wextra -Werror -Wconversion.
 *
 * Buffers: a payload is at most PHP_MAX_PAYLOAD (64) bytes; a serial frame with its delimiter at
 * most PHP_SERIAL_MAX_FRAME (72). Memory: the reassemblers hold PHP_RX_CHANNELS channels
 * (compile-time, default 64, 160 bytes: define -DPHP_RX_CHANNELS=1 for a 1-output amplifier, whose
 * setpoint reassembler is then 32 bytes; version 1 held 255 channels, 560 bytes, whatever the
 * amplifier) and a handshake receiver PHP_HS_RX_CHANNELS
 * outputs and inputs each (default 64; only a controller needs one).
 */
#ifndef PIEZOHIL_PROTO_H
#define PIEZOHIL_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PHP_PROTOCOL_VERSION 2u

/* Compile-time capacities (see the top of this file). */
#ifndef PHP_RX_CHANNELS
#define PHP_RX_CHANNELS 64u
#endif
#ifndef PHP_HS_RX_CHANNELS
#define PHP_HS_RX_CHANNELS 64u
#endif

/* ---- CAN IDs: id = (function << 4) | node, 11-bit standard IDs ---- */
#define PHP_NODE_BITS 4u
#define PHP_NODE_MASK 0x0Fu
enum php_function {
    PHP_FN_COMMAND = 0x01,     /* controller -> amplifier */
    PHP_FN_SETPOINT = 0x02,    /* controller -> amplifier */
    PHP_FN_SAMPLE = 0x03,      /* amplifier -> controller */
    PHP_FN_STATUS_CTRL = 0x05, /* controller -> amplifier heartbeat */
    PHP_FN_STATUS_AMP = 0x06,  /* amplifier -> controller heartbeat */
    PHP_FN_HANDSHAKE = 0x07    /* amplifier -> controller */
};
#define PHP_CAN_ID(fn, node) ((uint16_t)((((unsigned)(fn)) << PHP_NODE_BITS) | ((unsigned)(node) & PHP_NODE_MASK)))
#define PHP_ID_FUNCTION(id) ((uint8_t)(((unsigned)(id)) >> PHP_NODE_BITS))
#define PHP_ID_NODE(id) ((uint8_t)(((unsigned)(id)) & PHP_NODE_MASK))

enum php_state { PHP_STATE_IDLE = 0, PHP_STATE_ARMED = 1, PHP_STATE_FAULT = 2, PHP_STATE_ESTOP = 3 };
enum php_fault {
    PHP_FAULT_OVERVOLTAGE = 1u << 0, PHP_FAULT_OVERCURRENT = 1u << 1, PHP_FAULT_OVERTEMP = 1u << 2,
    PHP_FAULT_WATCHDOG = 1u << 3, PHP_FAULT_COMM = 1u << 4, PHP_FAULT_ESTOP = 1u << 5,
    PHP_FAULT_SENSOR = 1u << 6, PHP_FAULT_PROTOCOL = 1u << 7
};
enum php_command_code {
    PHP_CMD_ARM = 1, PHP_CMD_DISARM = 2, PHP_CMD_ESTOP = 3, PHP_CMD_CLEAR_FAULT = 4,
    PHP_CMD_REQUEST_HANDSHAKE = 5, PHP_CMD_IMPULSE = 16, PHP_CMD_SINE = 17, PHP_CMD_STOP_EXCITATION = 18,
    PHP_CMD_CHIRP = 19, PHP_CMD_RANDOM = 20
};
enum php_input_kind { PHP_INPUT_STRAIN = 1, PHP_INPUT_DISPLACEMENT = 2 };

enum php_role { PHP_ROLE_CONTROLLER = 0, PHP_ROLE_AMPLIFIER = 1 };

/* ---- sizes ---- */
#define PHP_CLASSIC_LEN 8u
#define PHP_FD_LEN 64u
#define PHP_MAX_PAYLOAD 64u   /* a payload buffer of this size holds any frame */
#define PHP_SET_HEADER_LEN 4u /* SAMPLE: seq u16, first u8, n u8 */
#define PHP_SETPOINT_HEADER_LEN 6u /* SETPOINT: seq u16, session u16, first u8, n u8 */
#define PHP_CPP_CLASSIC 2u  /* SAMPLE int16 channels per classic frame */
#define PHP_CPP_FD 30u      /* SAMPLE int16 channels per 64-byte frame (CAN FD and serial) */
#define PHP_SP_CPP_CLASSIC 1u /* SETPOINT channels per classic frame */
#define PHP_SP_CPP_FD 29u     /* SETPOINT channels per 64-byte frame */
#define PHP_STATUS_PAGES 3u
#define PHP_FIRST_EXCITATION_CODE 16u /* codes below carry session + key, from here excitation fields */
#define PHP_ESTOP_RELEASE_KEY 0x5AFEu /* CLEAR_FAULT key that releases an ESTOP latch */
#define PHP_COMM_BAD_FRAMES 20u       /* COMM fault: this many bad frames ... */
#define PHP_COMM_WINDOW_MS 100u       /* ... within one such window while ARMED */
#define PHP_MAX_CHANNELS 255u
#define PHP_TIME_PART 0xFFu /* first_channel value of the sample time part */
#define PHP_Q15 32767
#define PHP_HS_PAGE_HEADER 0x00u
#define PHP_HS_PAGE_LINK 0x01u   /* session, watchdog_ms, heartbeat_ms */
#define PHP_HS_PAGE_OUTPUT 0x40u /* + output index 0..63 */
#define PHP_HS_PAGE_INPUT 0x80u  /* + input index 0..63 */
#define PHP_HS_MAX_CHANNELS 64u
#define PHP_HS_LIMIT_FULL 65535u
#define PHP_CMD_AMPLITUDE_FS 10.0 /* N at +-32767 */
#define PHP_CMD_FREQUENCY_LSB 0.1 /* Hz */
#define PHP_CMD_DURATION_LSB 0.001 /* s */

/* Decode results: >= 0 success; negative: the counter a receiver should bump. */
enum php_result {
    PHP_OK = 0,
    PHP_E_TRUNCATED = -1, /* payload shorter than its layout */
    PHP_E_BAD_FIELD = -2, /* enum or index out of range */
    PHP_E_UNKNOWN_ID = -3,
    PHP_E_BAD_COBS = -4,
    PHP_E_BAD_CRC = -5,
    PHP_E_OVERSIZE = -6,
    PHP_E_OWN = -7,        /* a function our own role sends (our echo on a multicast bus) */
    PHP_E_OTHER_NODE = -8, /* our scheme, another node */
    PHP_E_CAPACITY = -9    /* a set larger than PHP_RX_CHANNELS / PHP_HS_RX_CHANNELS */
};

/* ---- receive filter: which function a frame is, if it is for this role and node ---- */
/* Returns the php_function (> 0) of a frame this role must decode, else PHP_E_OWN, PHP_E_OTHER_NODE
 * or PHP_E_UNKNOWN_ID (extended/remote frames must be dropped by the caller as PHP_E_UNKNOWN_ID). */
int php_rx_filter(uint16_t can_id, uint8_t my_node, enum php_role role);

/* ---- scaling: round half away from zero, saturate, NaN -> 0 (same doubles as the Python side) ---- */
int32_t php_round_sat(double x, int32_t lim);   /* to [-lim, lim] */
uint32_t php_round_sat_u(double x, uint32_t lim); /* to [0, lim] */
int16_t php_q15_from_si(double value, double full_scale); /* value * (32767.0 / full_scale) */
double php_q15_to_si(int16_t raw, double full_scale);     /* raw * (full_scale / 32767.0) */
/* Integer-only scaling (no FPU, no libm): a quantity in the device's own integer units (DAC codes,
 * mV, ADC counts) whose full scale is `full` units (1..2^30, the same physical full scale as the
 * handshake's float). Same rounding (half away from zero) and saturation as the double helpers:
 *   php_q15_to_units(raw, full)   = round(raw * full / 32767)
 *   php_q15_from_units(v, full)   = round(v * 32767 / full), saturated to [-32767, 32767]   */
int32_t php_q15_to_units(int16_t raw, int32_t full);
int16_t php_q15_from_units(int32_t value, int32_t full);
size_t php_fd_padded_len(size_t n); /* smallest valid CAN FD DLC length >= n (n <= 64) */

/* ---- channel sets. SAMPLE: seq u16, first u8, n u8, then k int16. SETPOINT (v2): seq u16,
 * session u16, first u8, n u8, then k int16. ---- */
typedef struct {
    uint16_t seq;
    uint16_t session; /* SETPOINT only (0 in SAMPLE parts) */
    uint8_t first; /* index of the first channel in this frame */
    uint8_t n;     /* channels in the whole set, 1..255 */
    uint8_t k;     /* channels in this frame: min((len-header)/2, n-first) */
    int16_t raw[PHP_CPP_FD];
} php_set_part_t;
/* SAMPLE channel part: writes 4 + 2k bytes, returns that length (pad: see php_frame_len). */
size_t php_set_part_encode(const php_set_part_t *p, uint8_t *out);
int php_set_part_decode(const uint8_t *buf, size_t len, php_set_part_t *p);
/* SETPOINT part: writes 6 + 2k bytes. */
size_t php_setpoint_part_encode(const php_set_part_t *p, uint8_t *out);
int php_setpoint_part_decode(const uint8_t *buf, size_t len, php_set_part_t *p);
/* SAMPLE part `index` (0..) of a set of n channels with `cpp` channels per frame, from all n raw values. */
size_t php_set_encode_part(uint16_t seq, uint8_t n, const int16_t *raw_all, unsigned cpp, unsigned index,
                           uint8_t *out);
/* Bytes on the wire of every frame of a SETPOINT (setpoint != 0) or SAMPLE set of n channels:
 * classic CAN 8; CAN FD (fd != 0) the padded length of its longest frame, the same for all its
 * frames (pad with zeros). Serial sends the payloads unpadded. */
size_t php_frame_len(int setpoint, unsigned n, int fd);

typedef struct {
    uint16_t seq;
    uint8_t n;
    uint32_t time_us;
} php_sample_time_t;
size_t php_sample_time_encode(const php_sample_time_t *t, uint8_t *out); /* 8 bytes */
int php_sample_time_decode(const uint8_t *buf, size_t len, php_sample_time_t *t);

/* Reassembly of one set (a set is complete when all n channels, and for samples the time part, of one
 * sequence number (and for setpoints one session) have arrived; a frame of another sequence number,
 * session or channel count discards the partial set and increments `incomplete_dropped`). Holds
 * PHP_RX_CHANNELS channels: a larger set returns PHP_E_CAPACITY (count it as a bad field). */
typedef struct {
    int64_t key; /* seq | session << 16; -1: nothing in progress */
    uint8_t n;
    uint8_t need_time, have_time;
    uint32_t time_us;
    uint16_t have; /* distinct channels received */
    uint8_t mask[(PHP_RX_CHANNELS + 7u) / 8u];
    int16_t raw[PHP_RX_CHANNELS];
    uint32_t incomplete_dropped;
} php_set_rx_t;
void php_set_rx_init(php_set_rx_t *rx, int need_time);
int php_set_rx_add_part(php_set_rx_t *rx, const php_set_part_t *p); /* 1 when complete, 0, or < 0 */
int php_set_rx_add_time(php_set_rx_t *rx, const php_sample_time_t *t); /* 1 when complete */
void php_set_rx_done(php_set_rx_t *rx); /* call after consuming a complete set */

/* ---- STATUS: three 8-byte pages sharing seq ---- */
typedef struct {
    uint8_t seq;
    uint8_t version;
    uint8_t state;   /* enum php_state */
    uint32_t faults; /* enum php_fault bits */
    uint16_t rx_ok, rx_bad, rejected; /* modulo 65536; rx_bad: damaged/malformed frames only */
    uint16_t session; /* amplifier: its current session; controller: the one it works in */
    uint16_t ack_seq; /* amplifier: last accepted SETPOINT seq; controller: last SAMPLE seq */
} php_status_t;
void php_status_encode(const php_status_t *s, uint8_t page0[8], uint8_t page1[8], uint8_t page2[8]);
/* Decodes one page into *s (0: version, state, faults; 1: counters; 2: session, ack); returns the page. */
int php_status_decode_page(const uint8_t *buf, size_t len, php_status_t *s);
/* Page pairing: feed every STATUS page; returns 1 when a complete status (all pages of one seq) is in
 * *out, 2 when page 0 of ANOTHER protocol version arrived (*out has seq, version, state, faults only:
 * the negotiation rule, act on the version), 0 while incomplete, < 0 for a bad page. */
typedef struct {
    int16_t seq; /* -1: nothing in progress */
    uint8_t have; /* bit per page */
    php_status_t s;
    uint32_t incomplete_dropped;
} php_status_rx_t;
void php_status_rx_init(php_status_rx_t *rx);
int php_status_rx_add(php_status_rx_t *rx, const uint8_t *buf, size_t len, php_status_t *out);

/* ---- COMMAND: one 8-byte frame ---- */
typedef struct {
    uint8_t code; /* enum php_command_code */
    uint8_t node; /* beam node of an excitation, 0 unused */
    int16_t amplitude; /* excitation codes: raw N * 32767/10 */
    uint16_t frequency; /* excitation codes: raw 0.1 Hz */
    uint16_t duration;  /* excitation codes: raw 1 ms, 0 = until stopped */
    uint16_t session;   /* state codes (< 16): the amplifier's session */
    uint16_t key;       /* state codes: PHP_ESTOP_RELEASE_KEY to release an ESTOP latch, else 0 */
} php_command_t;
size_t php_command_encode(const php_command_t *c, uint8_t *out);
int php_command_decode(const uint8_t *buf, size_t len, php_command_t *c);
void php_command_from_si(php_command_t *c, double amplitude_n, double frequency_hz, double duration_s);
void php_command_to_si(const php_command_t *c, double *amplitude_n, double *frequency_hz, double *duration_s);

/* ---- HANDSHAKE: header page, link page, one page per output, one per input, all sharing seq ---- */
typedef struct {
    uint8_t seq, version, node_id, n_outputs, n_inputs;
    uint16_t rate_hz;
    uint16_t session, watchdog_ms, heartbeat_ms; /* from the link page (0x01) */
} php_hs_header_t;
typedef struct {
    uint8_t index, seq;
    uint16_t limit; /* raw: fraction of full_scale * 65535 */
    float full_scale; /* V */
} php_hs_output_t;
typedef struct {
    uint8_t index, seq, kind; /* enum php_input_kind */
    float full_scale; /* SI: m/m or m */
} php_hs_input_t;
size_t php_hs_header_encode(const php_hs_header_t *h, uint8_t *out);
size_t php_hs_link_encode(const php_hs_header_t *h, uint8_t *out); /* the link page */
size_t php_hs_output_encode(const php_hs_output_t *o, uint8_t *out);
size_t php_hs_input_encode(const php_hs_input_t *i, uint8_t *out);
uint16_t php_hs_limit_from_si(double limit_v, float full_scale);
double php_hs_limit_to_si(uint16_t raw, float full_scale);
/* Decode any handshake page: returns its page byte (0, 1, 0x40+i, 0x80+i) and fills the matching
 * struct (page 1 fills h->session, watchdog_ms, heartbeat_ms; a session or watchdog of 0 is a bad field). */
int php_hs_decode_page(const uint8_t *buf, size_t len, php_hs_header_t *h, php_hs_output_t *o,
                       php_hs_input_t *i);
/* Page pairing (controller side): returns 1 when header, link page and every output and input page of
 * one seq are in (h, out[], in[]), 2 when the header of ANOTHER protocol version arrived (h has seq,
 * version, node, counts, rate: refuse it by name), 0 while incomplete, < 0 for a bad page or
 * PHP_E_CAPACITY when the amplifier declares more than PHP_HS_RX_CHANNELS outputs or inputs. */
typedef struct {
    int16_t seq;
    uint8_t have_header, have_link;
    php_hs_header_t h;
    uint8_t out_mask[(PHP_HS_RX_CHANNELS + 7u) / 8u], in_mask[(PHP_HS_RX_CHANNELS + 7u) / 8u];
    php_hs_output_t out[PHP_HS_RX_CHANNELS];
    php_hs_input_t in[PHP_HS_RX_CHANNELS];
    uint32_t incomplete_dropped;
} php_hs_rx_t;
void php_hs_rx_init(php_hs_rx_t *rx);
int php_hs_rx_add(php_hs_rx_t *rx, const uint8_t *buf, size_t len);

/* ---- serial framing: COBS(id_lo id_hi payload crc32_le) 0x00 ---- */
#define PHP_SERIAL_MAX_RAW (2u + PHP_FD_LEN + 4u)
#define PHP_SERIAL_MAX_ENCODED (PHP_SERIAL_MAX_RAW + 1u)
#define PHP_SERIAL_MAX_FRAME (PHP_SERIAL_MAX_ENCODED + 1u) /* with the delimiter */
uint32_t php_crc32(const uint8_t *data, size_t len); /* CRC-32/ISO-HDLC, = zlib.crc32 */
size_t php_cobs_encode(const uint8_t *in, size_t len, uint8_t *out); /* out >= len + len/254 + 1 */
int php_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len); /* PHP_OK/E_BAD_COBS */
/* Full frame with trailing 0x00; returns its length (<= PHP_SERIAL_MAX_FRAME), 0 if len > 64. */
size_t php_serial_frame(uint16_t can_id, const uint8_t *payload, size_t len, uint8_t *out);
/* One packet without its delimiter -> id and payload; PHP_OK or a negative php_result. */
int php_serial_unframe(const uint8_t *pkt, size_t n, uint16_t *can_id, uint8_t *payload, size_t *len);

/* Byte-at-a-time receiver with resynchronisation on 0x00. */
typedef struct {
    uint8_t buf[PHP_SERIAL_MAX_ENCODED];
    size_t len;
    int skipping; /* in an oversize run: drop until 0x00 */
} php_serial_rx_t;
void php_serial_rx_init(php_serial_rx_t *rx);
/* Returns 1 with can_id, payload and len set when `byte` completes a valid frame, 0 when nothing is
 * complete yet, or a negative php_result when a bad frame was dropped. */
int php_serial_rx_byte(php_serial_rx_t *rx, uint8_t byte, uint16_t *can_id, uint8_t *payload, size_t *len);

#ifdef __cplusplus
}
#endif
#endif /* PIEZOHIL_PROTO_H */
