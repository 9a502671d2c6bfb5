/* piezohil wire protocol, C99 implementation. See piezohil_proto.h. */
#include "piezohil_proto.h"

#include <string.h>

/* ---- little-endian helpers ---- */
static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static void putf32(uint8_t *p, float f) { uint32_t u; memcpy(&u, &f, 4); put32(p, u); }
static float getf32(const uint8_t *p) { uint32_t u = get32(p); float f; memcpy(&f, &u, 4); return f; }
static int valid_fs(float f) { return f > 0.0f && f <= 3.4028234663852886e38f; } /* false for NaN, inf */

/* ---- receive filter ---- */
int php_rx_filter(uint16_t can_id, uint8_t my_node, enum php_role role) {
    unsigned fn = (unsigned)can_id >> PHP_NODE_BITS;
    int ours = fn == PHP_FN_COMMAND || fn == PHP_FN_SETPOINT || fn == PHP_FN_SAMPLE || fn == PHP_FN_STATUS_CTRL ||
               fn == PHP_FN_STATUS_AMP || fn == PHP_FN_HANDSHAKE;
    int own;
    if (can_id > 0x7FFu || !ours) return PHP_E_UNKNOWN_ID;
    if ((can_id & PHP_NODE_MASK) != (my_node & PHP_NODE_MASK)) return PHP_E_OTHER_NODE;
    own = role == PHP_ROLE_CONTROLLER ? (fn == PHP_FN_COMMAND || fn == PHP_FN_SETPOINT || fn == PHP_FN_STATUS_CTRL)
                                      : (fn == PHP_FN_SAMPLE || fn == PHP_FN_STATUS_AMP || fn == PHP_FN_HANDSHAKE);
    return own ? PHP_E_OWN : (int)fn;
}

/* ---- scaling ---- */
int32_t php_round_sat(double x, int32_t lim) {
    if (x >= 0.0) return x < (double)lim ? (int32_t)(x + 0.5) : lim;
    if (x < 0.0) return x > -(double)lim ? -(int32_t)(0.5 - x) : -lim;
    return 0; /* NaN */
}
uint32_t php_round_sat_u(double x, uint32_t lim) {
    if (x > 0.0) return x < (double)lim ? (uint32_t)(x + 0.5) : lim;
    return 0;
}
int16_t php_q15_from_si(double value, double full_scale) {
    return (int16_t)php_round_sat(value * (32767.0 / full_scale), PHP_Q15);
}
double php_q15_to_si(int16_t raw, double full_scale) { return raw * (full_scale / 32767.0); }

/* round(a * b / d), half away from zero, for d > 0, in 64-bit integers: |a * b| < 2^62 here. */
static int64_t muldiv_round(int64_t a, int64_t b, int64_t d) {
    int64_t p = a * b;
    int64_t q = ((p < 0 ? -p : p) * 2 + d) / (2 * d);
    return p < 0 ? -q : q;
}
int32_t php_q15_to_units(int16_t raw, int32_t full) {
    if (full <= 0 || full > (1L << 30)) return 0;
    return (int32_t)muldiv_round(raw, full, PHP_Q15);
}
int16_t php_q15_from_units(int32_t value, int32_t full) {
    int64_t q;
    if (full <= 0 || full > (1L << 30)) return 0;
    q = muldiv_round(value, PHP_Q15, full);
    if (q > PHP_Q15) q = PHP_Q15;
    if (q < -PHP_Q15) q = -PHP_Q15;
    return (int16_t)q;
}
size_t php_fd_padded_len(size_t n) {
    static const uint8_t lens[] = {8, 12, 16, 20, 24, 32, 48, 64};
    size_t i;
    if (n <= 8) return n;
    for (i = 0; i < sizeof lens; i++)
        if (lens[i] >= n) return lens[i];
    return 0;
}

/* ---- channel sets ---- */
size_t php_set_part_encode(const php_set_part_t *p, uint8_t *out) {
    unsigned j;
    put16(out, p->seq);
    out[2] = p->first;
    out[3] = p->n;
    for (j = 0; j < p->k; j++) put16(out + 4 + 2 * j, (uint16_t)p->raw[j]);
    return PHP_SET_HEADER_LEN + 2u * p->k;
}
int php_set_part_decode(const uint8_t *buf, size_t len, php_set_part_t *p) {
    unsigned j, k;
    if (len < 6) return PHP_E_TRUNCATED;
    p->seq = get16(buf);
    p->session = 0;
    p->first = buf[2];
    p->n = buf[3];
    if (p->first >= p->n) return PHP_E_BAD_FIELD;
    k = (unsigned)((len - 4) / 2);
    if (k > PHP_CPP_FD) k = PHP_CPP_FD;
    if (k > (unsigned)(p->n - p->first)) k = (unsigned)(p->n - p->first);
    p->k = (uint8_t)k;
    for (j = 0; j < k; j++) p->raw[j] = (int16_t)get16(buf + 4 + 2 * j);
    return PHP_OK;
}
size_t php_setpoint_part_encode(const php_set_part_t *p, uint8_t *out) {
    unsigned j;
    put16(out, p->seq);
    put16(out + 2, p->session);
    out[4] = p->first;
    out[5] = p->n;
    for (j = 0; j < p->k; j++) put16(out + 6 + 2 * j, (uint16_t)p->raw[j]);
    return PHP_SETPOINT_HEADER_LEN + 2u * p->k;
}
int php_setpoint_part_decode(const uint8_t *buf, size_t len, php_set_part_t *p) {
    unsigned j, k;
    if (len < PHP_SETPOINT_HEADER_LEN + 2u) return PHP_E_TRUNCATED;
    p->seq = get16(buf);
    p->session = get16(buf + 2);
    p->first = buf[4];
    p->n = buf[5];
    if (p->first >= p->n) return PHP_E_BAD_FIELD;
    k = (unsigned)((len - PHP_SETPOINT_HEADER_LEN) / 2);
    if (k > PHP_SP_CPP_FD) k = PHP_SP_CPP_FD;
    if (k > (unsigned)(p->n - p->first)) k = (unsigned)(p->n - p->first);
    p->k = (uint8_t)k;
    for (j = 0; j < k; j++) p->raw[j] = (int16_t)get16(buf + 6 + 2 * j);
    return PHP_OK;
}
size_t php_frame_len(int setpoint, unsigned n, int fd) {
    unsigned k;
    if (!fd) return PHP_CLASSIC_LEN;
    if (setpoint) {
        k = n < PHP_SP_CPP_FD ? n : PHP_SP_CPP_FD;
        return php_fd_padded_len(PHP_SETPOINT_HEADER_LEN + 2u * k);
    }
    k = n < PHP_CPP_FD ? n : PHP_CPP_FD;
    return php_fd_padded_len(PHP_SET_HEADER_LEN + 2u * k > 8u ? PHP_SET_HEADER_LEN + 2u * k : 8u);
}
size_t php_set_encode_part(uint16_t seq, uint8_t n, const int16_t *raw_all, unsigned cpp, unsigned index,
                           uint8_t *out) {
    php_set_part_t p;
    unsigned first = index * cpp, k;
    if (cpp > PHP_CPP_FD || first >= n) return 0;
    k = n - first < cpp ? n - first : cpp;
    p.seq = seq;
    p.session = 0;
    p.first = (uint8_t)first;
    p.n = n;
    p.k = (uint8_t)k;
    memcpy(p.raw, raw_all + first, k * sizeof(int16_t));
    return php_set_part_encode(&p, out);
}
size_t php_sample_time_encode(const php_sample_time_t *t, uint8_t *out) {
    put16(out, t->seq);
    out[2] = PHP_TIME_PART;
    out[3] = t->n;
    put32(out + 4, t->time_us);
    return 8;
}
int php_sample_time_decode(const uint8_t *buf, size_t len, php_sample_time_t *t) {
    if (len < 8) return PHP_E_TRUNCATED;
    if (buf[2] != PHP_TIME_PART || buf[3] == 0) return PHP_E_BAD_FIELD;
    t->seq = get16(buf);
    t->n = buf[3];
    t->time_us = get32(buf + 4);
    return PHP_OK;
}

void php_set_rx_init(php_set_rx_t *rx, int need_time) {
    memset(rx, 0, sizeof *rx);
    rx->key = -1;
    rx->need_time = (uint8_t)(need_time != 0);
}
static void set_rx_start(php_set_rx_t *rx, int64_t key, uint8_t n) {
    if (rx->key != -1) rx->incomplete_dropped++;
    rx->key = key;
    rx->n = n;
    rx->have = 0;
    rx->have_time = 0;
    memset(rx->mask, 0, sizeof rx->mask);
}
static int set_rx_complete(const php_set_rx_t *rx) {
    return rx->have == rx->n && (rx->have_time || !rx->need_time);
}
int php_set_rx_add_part(php_set_rx_t *rx, const php_set_part_t *p) {
    unsigned j;
    int64_t key = (int64_t)p->seq | ((int64_t)p->session << 16);
    if (p->n > PHP_RX_CHANNELS) return PHP_E_CAPACITY;
    if (rx->key != key || rx->n != p->n) set_rx_start(rx, key, p->n);
    for (j = 0; j < p->k; j++) {
        unsigned c = (unsigned)p->first + j;
        if (!(rx->mask[c >> 3] & (1u << (c & 7)))) {
            rx->mask[c >> 3] = (uint8_t)(rx->mask[c >> 3] | (1u << (c & 7)));
            rx->have++;
        }
        rx->raw[c] = p->raw[j];
    }
    return set_rx_complete(rx);
}
int php_set_rx_add_time(php_set_rx_t *rx, const php_sample_time_t *t) {
    if (t->n > PHP_RX_CHANNELS) return PHP_E_CAPACITY;
    if (rx->key != (int64_t)t->seq || rx->n != t->n) set_rx_start(rx, t->seq, t->n);
    rx->time_us = t->time_us;
    rx->have_time = 1;
    return set_rx_complete(rx);
}
void php_set_rx_done(php_set_rx_t *rx) { rx->key = -1; rx->have = 0; rx->have_time = 0; }

/* ---- status ---- */
void php_status_encode(const php_status_t *s, uint8_t page0[8], uint8_t page1[8], uint8_t page2[8]) {
    page0[0] = 0; page0[1] = s->seq; page0[2] = s->version; page0[3] = s->state;
    put32(page0 + 4, s->faults);
    page1[0] = 1; page1[1] = s->seq;
    put16(page1 + 2, s->rx_ok); put16(page1 + 4, s->rx_bad); put16(page1 + 6, s->rejected);
    page2[0] = 2; page2[1] = s->seq;
    put16(page2 + 2, s->session); put16(page2 + 4, s->ack_seq); put16(page2 + 6, 0);
}
int php_status_decode_page(const uint8_t *buf, size_t len, php_status_t *s) {
    if (len < 8) return PHP_E_TRUNCATED;
    if (buf[0] == 0) {
        if (buf[3] > PHP_STATE_ESTOP) return PHP_E_BAD_FIELD;
        s->seq = buf[1]; s->version = buf[2]; s->state = buf[3]; s->faults = get32(buf + 4);
        return 0;
    }
    if (buf[0] == 1) {
        s->seq = buf[1]; s->rx_ok = get16(buf + 2); s->rx_bad = get16(buf + 4); s->rejected = get16(buf + 6);
        return 1;
    }
    if (buf[0] == 2) {
        s->seq = buf[1]; s->session = get16(buf + 2); s->ack_seq = get16(buf + 4);
        return 2;
    }
    return PHP_E_BAD_FIELD;
}
void php_status_rx_init(php_status_rx_t *rx) { memset(rx, 0, sizeof *rx); rx->seq = -1; }
int php_status_rx_add(php_status_rx_t *rx, const uint8_t *buf, size_t len, php_status_t *out) {
    php_status_t page;
    int r;
    memset(&page, 0, sizeof page);
    r = php_status_decode_page(buf, len, &page);
    if (r < 0) return r;
    if (r == 0 && page.version != PHP_PROTOCOL_VERSION) { /* negotiation: report page 0 alone */
        *out = page;
        rx->seq = -1; rx->have = 0;
        return 2;
    }
    if (rx->seq != (int16_t)page.seq) {
        if (rx->have) rx->incomplete_dropped++;
        rx->seq = (int16_t)page.seq;
        rx->have = 0;
        memset(&rx->s, 0, sizeof rx->s);
        rx->s.seq = page.seq;
    }
    if (r == 0) { rx->s.version = page.version; rx->s.state = page.state; rx->s.faults = page.faults; }
    else if (r == 1) { rx->s.rx_ok = page.rx_ok; rx->s.rx_bad = page.rx_bad; rx->s.rejected = page.rejected; }
    else { rx->s.session = page.session; rx->s.ack_seq = page.ack_seq; }
    rx->have = (uint8_t)(rx->have | (1u << (unsigned)r));
    if (rx->have != 7u) return 0;
    *out = rx->s;
    rx->seq = -1; rx->have = 0;
    return 1;
}

/* ---- command ---- */
static int command_code_valid(uint8_t c) { return (c >= 1 && c <= 5) || (c >= 16 && c <= 20); }
size_t php_command_encode(const php_command_t *c, uint8_t *out) {
    out[0] = c->code; out[1] = c->node;
    if (c->code < PHP_FIRST_EXCITATION_CODE) {
        put16(out + 2, c->session); put16(out + 4, c->key); put16(out + 6, 0);
    } else {
        put16(out + 2, (uint16_t)c->amplitude); put16(out + 4, c->frequency); put16(out + 6, c->duration);
    }
    return 8;
}
int php_command_decode(const uint8_t *buf, size_t len, php_command_t *c) {
    if (len < 8) return PHP_E_TRUNCATED;
    if (!command_code_valid(buf[0])) return PHP_E_BAD_FIELD;
    c->code = buf[0]; c->node = buf[1];
    if (c->code < PHP_FIRST_EXCITATION_CODE) {
        c->session = get16(buf + 2); c->key = get16(buf + 4);
        c->amplitude = 0; c->frequency = 0; c->duration = 0;
    } else {
        c->amplitude = (int16_t)get16(buf + 2); c->frequency = get16(buf + 4); c->duration = get16(buf + 6);
        c->session = 0; c->key = 0;
    }
    return PHP_OK;
}
void php_command_from_si(php_command_t *c, double amplitude_n, double frequency_hz, double duration_s) {
    c->amplitude = (int16_t)php_round_sat(amplitude_n * (32767.0 / PHP_CMD_AMPLITUDE_FS), PHP_Q15);
    c->frequency = (uint16_t)php_round_sat_u(frequency_hz * 10.0, 0xFFFFu);
    c->duration = (uint16_t)php_round_sat_u(duration_s * 1000.0, 0xFFFFu);
}
void php_command_to_si(const php_command_t *c, double *amplitude_n, double *frequency_hz, double *duration_s) {
    *amplitude_n = c->amplitude * (PHP_CMD_AMPLITUDE_FS / 32767.0);
    *frequency_hz = c->frequency * PHP_CMD_FREQUENCY_LSB;
    *duration_s = c->duration * PHP_CMD_DURATION_LSB;
}

/* ---- handshake ---- */
size_t php_hs_header_encode(const php_hs_header_t *h, uint8_t *out) {
    out[0] = PHP_HS_PAGE_HEADER; out[1] = h->seq; out[2] = h->version; out[3] = h->node_id;
    out[4] = h->n_outputs; out[5] = h->n_inputs; put16(out + 6, h->rate_hz);
    return 8;
}
size_t php_hs_link_encode(const php_hs_header_t *h, uint8_t *out) {
    out[0] = PHP_HS_PAGE_LINK; out[1] = h->seq;
    put16(out + 2, h->session); put16(out + 4, h->watchdog_ms); put16(out + 6, h->heartbeat_ms);
    return 8;
}
size_t php_hs_output_encode(const php_hs_output_t *o, uint8_t *out) {
    out[0] = (uint8_t)(PHP_HS_PAGE_OUTPUT + o->index); out[1] = o->seq;
    put16(out + 2, o->limit); putf32(out + 4, o->full_scale);
    return 8;
}
size_t php_hs_input_encode(const php_hs_input_t *i, uint8_t *out) {
    out[0] = (uint8_t)(PHP_HS_PAGE_INPUT + i->index); out[1] = i->seq; out[2] = i->kind; out[3] = 0;
    putf32(out + 4, i->full_scale);
    return 8;
}
uint16_t php_hs_limit_from_si(double limit_v, float full_scale) {
    return (uint16_t)php_round_sat_u(limit_v / (double)full_scale * 65535.0, PHP_HS_LIMIT_FULL);
}
double php_hs_limit_to_si(uint16_t raw, float full_scale) { return raw * (double)full_scale / 65535.0; }
int php_hs_decode_page(const uint8_t *buf, size_t len, php_hs_header_t *h, php_hs_output_t *o,
                       php_hs_input_t *i) {
    uint8_t page;
    if (len < 8) return PHP_E_TRUNCATED;
    page = buf[0];
    if (page == PHP_HS_PAGE_HEADER) {
        if (buf[4] > PHP_HS_MAX_CHANNELS || buf[5] > PHP_HS_MAX_CHANNELS || buf[3] > PHP_NODE_MASK)
            return PHP_E_BAD_FIELD;
        h->seq = buf[1]; h->version = buf[2]; h->node_id = buf[3]; h->n_outputs = buf[4]; h->n_inputs = buf[5];
        h->rate_hz = get16(buf + 6);
    } else if (page == PHP_HS_PAGE_LINK) {
        if (get16(buf + 2) == 0 || get16(buf + 4) == 0) return PHP_E_BAD_FIELD;
        h->seq = buf[1]; h->session = get16(buf + 2); h->watchdog_ms = get16(buf + 4);
        h->heartbeat_ms = get16(buf + 6);
    } else if (page >= PHP_HS_PAGE_OUTPUT && page < PHP_HS_PAGE_INPUT) {
        float fs = getf32(buf + 4);
        if (!valid_fs(fs)) return PHP_E_BAD_FIELD;
        o->index = (uint8_t)(page - PHP_HS_PAGE_OUTPUT); o->seq = buf[1]; o->limit = get16(buf + 2);
        o->full_scale = fs;
    } else if (page >= PHP_HS_PAGE_INPUT && page < PHP_HS_PAGE_INPUT + PHP_HS_MAX_CHANNELS) {
        float fs = getf32(buf + 4);
        if (!valid_fs(fs) || (buf[2] != PHP_INPUT_STRAIN && buf[2] != PHP_INPUT_DISPLACEMENT))
            return PHP_E_BAD_FIELD;
        i->index = (uint8_t)(page - PHP_HS_PAGE_INPUT); i->seq = buf[1]; i->kind = buf[2]; i->full_scale = fs;
    } else {
        return PHP_E_BAD_FIELD;
    }
    return page;
}

void php_hs_rx_init(php_hs_rx_t *rx) { memset(rx, 0, sizeof *rx); rx->seq = -1; }
static void hs_rx_start(php_hs_rx_t *rx, uint8_t seq) {
    if (rx->seq != -1) rx->incomplete_dropped++;
    rx->seq = seq;
    rx->have_header = 0; rx->have_link = 0;
    memset(rx->out_mask, 0, sizeof rx->out_mask);
    memset(rx->in_mask, 0, sizeof rx->in_mask);
}
static int mask_full(const uint8_t *mask, unsigned n) {
    unsigned i;
    for (i = 0; i < n; i++)
        if (!(mask[i >> 3] & (1u << (i & 7)))) return 0;
    return 1;
}
int php_hs_rx_add(php_hs_rx_t *rx, const uint8_t *buf, size_t len) {
    php_hs_header_t h;
    php_hs_output_t o;
    php_hs_input_t in;
    int page;
    memset(&h, 0, sizeof h);
    page = php_hs_decode_page(buf, len, &h, &o, &in);
    if (page < 0) return page;
    if (page == (int)PHP_HS_PAGE_HEADER && h.version != PHP_PROTOCOL_VERSION) { /* negotiation */
        rx->h = h;
        rx->seq = -1;
        return 2;
    }
    if (rx->seq != (int16_t)buf[1]) hs_rx_start(rx, buf[1]);
    if (page == (int)PHP_HS_PAGE_HEADER) {
        if (h.n_outputs > PHP_HS_RX_CHANNELS || h.n_inputs > PHP_HS_RX_CHANNELS) return PHP_E_CAPACITY;
        rx->h.seq = h.seq; rx->h.version = h.version; rx->h.node_id = h.node_id;
        rx->h.n_outputs = h.n_outputs; rx->h.n_inputs = h.n_inputs; rx->h.rate_hz = h.rate_hz;
        rx->have_header = 1;
    } else if (page == (int)PHP_HS_PAGE_LINK) {
        rx->h.session = h.session; rx->h.watchdog_ms = h.watchdog_ms; rx->h.heartbeat_ms = h.heartbeat_ms;
        rx->have_link = 1;
    } else if (page < (int)PHP_HS_PAGE_INPUT) {
        if (o.index >= PHP_HS_RX_CHANNELS) return PHP_E_CAPACITY;
        rx->out[o.index] = o;
        rx->out_mask[o.index >> 3] = (uint8_t)(rx->out_mask[o.index >> 3] | (1u << (o.index & 7u)));
    } else {
        if (in.index >= PHP_HS_RX_CHANNELS) return PHP_E_CAPACITY;
        rx->in[in.index] = in;
        rx->in_mask[in.index >> 3] = (uint8_t)(rx->in_mask[in.index >> 3] | (1u << (in.index & 7u)));
    }
    if (!rx->have_header || !rx->have_link || !mask_full(rx->out_mask, rx->h.n_outputs) ||
        !mask_full(rx->in_mask, rx->h.n_inputs))
        return 0;
    rx->seq = -1;
    return 1;
}

/* ---- serial framing ---- */
uint32_t php_crc32(const uint8_t *data, size_t len) {
    uint32_t crc = 0xFFFFFFFFu;
    size_t i;
    int b;
    for (i = 0; i < len; i++) {
        crc ^= data[i];
        for (b = 0; b < 8; b++) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return crc ^ 0xFFFFFFFFu;
}
size_t php_cobs_encode(const uint8_t *in, size_t len, uint8_t *out) {
    size_t r = 0, w = 1, code_at = 0;
    uint8_t code = 1;
    while (r < len) {
        if (in[r] == 0) {
            out[code_at] = code; code = 1; code_at = w++;
        } else {
            out[w++] = in[r];
            if (++code == 0xFF) {
                out[code_at] = code;
                if (r + 1 == len) return w; /* a full block at the very end needs no trailing code */
                code = 1;
                code_at = w++;
            }
        }
        r++;
    }
    out[code_at] = code;
    return w;
}
int php_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len) {
    size_t r = 0, w = 0;
    while (r < len) {
        uint8_t code = in[r++];
        unsigned j;
        if (code == 0) return PHP_E_BAD_COBS;
        for (j = 1; j < code; j++) {
            if (r >= len || in[r] == 0) return PHP_E_BAD_COBS;
            out[w++] = in[r++];
        }
        if (code != 0xFF && r < len) out[w++] = 0;
    }
    *out_len = w;
    return PHP_OK;
}
size_t php_serial_frame(uint16_t can_id, const uint8_t *payload, size_t len, uint8_t *out) {
    uint8_t raw[PHP_SERIAL_MAX_RAW];
    size_t n;
    if (len > PHP_FD_LEN) return 0;
    put16(raw, can_id);
    memcpy(raw + 2, payload, len);
    put32(raw + 2 + len, php_crc32(raw, 2 + len));
    n = php_cobs_encode(raw, len + 6, out);
    out[n] = 0;
    return n + 1;
}
int php_serial_unframe(const uint8_t *pkt, size_t n, uint16_t *can_id, uint8_t *payload, size_t *len) {
    uint8_t raw[PHP_SERIAL_MAX_ENCODED];
    size_t rl;
    if (n > PHP_SERIAL_MAX_ENCODED) return PHP_E_OVERSIZE;
    if (php_cobs_decode(pkt, n, raw, &rl) != PHP_OK) return PHP_E_BAD_COBS;
    if (rl < 7) return PHP_E_TRUNCATED;
    if (php_crc32(raw, rl - 4) != get32(raw + rl - 4)) return PHP_E_BAD_CRC;
    if (rl - 6 > PHP_FD_LEN) return PHP_E_OVERSIZE;
    *can_id = get16(raw);
    *len = rl - 6;
    memcpy(payload, raw + 2, *len);
    return PHP_OK;
}
void php_serial_rx_init(php_serial_rx_t *rx) { rx->len = 0; rx->skipping = 0; }
int php_serial_rx_byte(php_serial_rx_t *rx, uint8_t byte, uint16_t *can_id, uint8_t *payload, size_t *len) {
    int r;
    if (byte != 0) {
        if (rx->skipping) return 0;
        if (rx->len >= sizeof rx->buf) { rx->len = 0; rx->skipping = 1; return PHP_E_OVERSIZE; }
        rx->buf[rx->len++] = byte;
        return 0;
    }
    if (rx->skipping) { rx->skipping = 0; return 0; }
    if (rx->len == 0) return 0; /* empty frame: delimiter run */
    r = php_serial_unframe(rx->buf, rx->len, can_id, payload, len);
    rx->len = 0;
    return r == PHP_OK ? 1 : r;
}
