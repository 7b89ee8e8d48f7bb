/*
 * BoxFriction: box-ground friction as an FMI 2.0 Co-Simulation FMU.
 *
 * Regularised Coulomb friction with a Stribeck static-to-kinetic transition
 * plus a viscous term, distributed uniformly over a rectangular footprint and
 * integrated with an 8 x 8 Gauss-Legendre rule.  Purely algebraic (no states):
 * outputs are a function of the current inputs and parameters and are
 * recomputed lazily whenever an input or parameter changed.
 *
 * The equations are documented in ../README.md; kinopush.fmu.friction.
 * reference_friction is the Python twin of box_friction_eval() below and the
 * two must stay in lock-step (same quadrature, same formula).
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{5b7f3c1e-2a94-4d6b-8e0f-b0c5f1a7d2e3}"

/* ---- value references (must match modelDescription.xml) ---------------- */
enum {
    VR_VX = 0, VR_VY = 1, VR_WZ = 2, VR_FN = 3,
    VR_FX = 10, VR_FY = 11, VR_MX = 12, VR_MY = 13, VR_MZ = 14,
    VR_MU_S = 20, VR_MU_K = 21, VR_V_STRIBECK = 22, VR_V_EPS = 23,
    VR_C_VISC = 24, VR_LENGTH = 25, VR_WIDTH = 26, VR_HEIGHT = 27
};

#define N_INPUTS 4
#define N_OUTPUTS 5
#define N_PARAMS 8

/* ---- quadrature: 8-point Gauss-Legendre on [-1, 1] ---------------------- */
#define NQ 8
static const double GL_X[NQ] = {
    -0.96028985649753618, -0.79666647741362673, -0.52553240991632899, -0.18343464249564978,
     0.18343464249564978,  0.52553240991632899,  0.79666647741362673,  0.96028985649753618
};
static const double GL_W[NQ] = {
    0.10122853629037706, 0.22238103445337443, 0.31370664587788688, 0.36268378337836166,
    0.36268378337836166, 0.31370664587788688, 0.22238103445337443, 0.10122853629037706
};

typedef enum { ST_INSTANTIATED, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR } ModelState;

typedef struct {
    /* parameters, index = vr - VR_MU_S */
    double p[N_PARAMS];
    double in[N_INPUTS];
    double out[N_OUTPUTS];
    int dirty;
    double time;
    ModelState state;
    int logging_on;
    char instance_name[128];
    fmi2CallbackFunctions cb;
} Model;

static const char *PARAM_NAMES[N_PARAMS] = {
    "mu_s", "mu_k", "v_stribeck", "v_eps", "c_visc", "length", "width", "height"
};
static const double PARAM_START[N_PARAMS] = {0.6, 0.5, 0.05, 1e-3, 5.0, 0.5, 0.4, 0.4};
static const char *INPUT_NAMES[N_INPUTS] = {"vx", "vy", "wz", "fn"};

#define P_MU_S 0
#define P_MU_K 1
#define P_V_STRIBECK 2
#define P_V_EPS 3
#define P_C_VISC 4
#define P_LENGTH 5
#define P_WIDTH 6
#define P_HEIGHT 7

/* ---- logging ------------------------------------------------------------ */
static void log_msg(Model *m, fmi2Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (m == NULL || m->cb.logger == NULL) return;
    /* errors are always reported; everything else only with loggingOn */
    if (status < fmi2Error && !m->logging_on) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    /* the formatted text is passed as the format string: make sure it holds no '%' */
    for (char *c = buf; *c; ++c) if (*c == '%') *c = '#';
    m->cb.logger(m->cb.componentEnvironment, m->instance_name, status, category, buf);
}

#define LOG_ERR(m, ...) log_msg((m), fmi2Error, "logStatusError", __VA_ARGS__)

/* ---- the model ---------------------------------------------------------- */
static void box_friction_eval(const double *p, const double *in, double *out) {
    const double mu_s = p[P_MU_S], mu_k = p[P_MU_K], vs = p[P_V_STRIBECK];
    const double eps2 = p[P_V_EPS] * p[P_V_EPS], c = p[P_C_VISC];
    const double hl = 0.5 * p[P_LENGTH], hw = 0.5 * p[P_WIDTH];
    const double vx = in[0], vy = in[1], wz = in[2];
    const double fn = in[3] > 0.0 ? in[3] : 0.0; /* no tension from the ground */
    double fx = 0.0, fy = 0.0, mz = 0.0;
    int i, j;

    /* Uniform pressure fn/(L W) times dA = (L W / 4) w_i w_j: the (L W) cancels,
     * and likewise for the viscous coefficient c/(L W). */
    for (i = 0; i < NQ; ++i) {
        const double x = hl * GL_X[i];
        for (j = 0; j < NQ; ++j) {
            const double y = hw * GL_X[j];
            const double a = 0.25 * GL_W[i] * GL_W[j];
            const double sx = vx - wz * y;
            const double sy = vy + wz * x;
            const double s2 = sx * sx + sy * sy;
            const double r = sqrt(s2) / vs;
            const double mu = mu_k + (mu_s - mu_k) * exp(-r * r);
            const double g = a * (fn * mu / sqrt(s2 + eps2) + c);
            const double tx = -g * sx;
            const double ty = -g * sy;
            fx += tx;
            fy += ty;
            mz += x * ty - y * tx;
        }
    }
    out[0] = fx;
    out[1] = fy;
    out[2] = 0.5 * p[P_HEIGHT] * fy;  /* mx = (h/2) fy   : r = (0,0,-h/2), M = r x F */
    out[3] = -0.5 * p[P_HEIGHT] * fx; /* my = -(h/2) fx */
    out[4] = mz;
}

/* Range check of a single parameter; returns NULL if ok, else the allowed range. */
static const char *param_range_violation(int k, double v) {
    if (!isfinite(v)) return "a finite number";
    switch (k) {
    case P_MU_S: return (v > 0.0 && v <= 2.0) ? NULL : "0 < mu_s <= 2";
    case P_MU_K: return (v > 0.0 && v <= 2.0) ? NULL : "0 < mu_k <= mu_s <= 2";
    case P_V_STRIBECK: return v > 0.0 ? NULL : "v_stribeck > 0";
    case P_V_EPS: return v > 0.0 ? NULL : "v_eps > 0";
    case P_C_VISC: return v >= 0.0 ? NULL : "c_visc >= 0";
    case P_LENGTH: return v > 0.0 ? NULL : "length > 0";
    case P_WIDTH: return v > 0.0 ? NULL : "width > 0";
    case P_HEIGHT: return v > 0.0 ? NULL : "height > 0";
    default: return "unknown parameter";
    }
}

static fmi2Status check_cross_constraints(Model *m) {
    if (m->p[P_MU_K] > m->p[P_MU_S]) {
        LOG_ERR(m, "Parameter mu_k = %.17g rejected: must satisfy mu_k <= mu_s (mu_s = %.17g).",
                m->p[P_MU_K], m->p[P_MU_S]);
        m->state = ST_ERROR;
        return fmi2Error;
    }
    return fmi2OK;
}

/* ---- FMI 2.0 common functions ------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    Model *m = (Model *)c;
    (void)nCategories; (void)categories;
    if (m == NULL) return fmi2Error;
    m->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Model *m;
    int k;
    (void)fmuResourceLocation; (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL)
        return NULL;
    m = (Model *)functions->allocateMemory(1, sizeof(Model));
    if (m == NULL) return NULL;
    memset(m, 0, sizeof *m);
    m->cb = *functions;
    m->logging_on = loggingOn ? 1 : 0;
    snprintf(m->instance_name, sizeof m->instance_name, "%s", instanceName ? instanceName : "BoxFriction");
    if (fmuType != fmi2CoSimulation) {
        LOG_ERR(m, "BoxFriction supports Co-Simulation only.");
        functions->freeMemory(m);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, MODEL_GUID) != 0) {
        LOG_ERR(m, "Wrong GUID (expected " MODEL_GUID ").");
        functions->freeMemory(m);
        return NULL;
    }
    for (k = 0; k < N_PARAMS; ++k) m->p[k] = PARAM_START[k];
    m->dirty = 1;
    m->state = ST_INSTANTIATED;
    return (fmi2Component)m;
}

void fmi2FreeInstance(fmi2Component c) {
    Model *m = (Model *)c;
    if (m == NULL) return;
    m->cb.freeMemory(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Model *m = (Model *)c;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (m == NULL) return fmi2Error;
    if (m->state != ST_INSTANTIATED) {
        LOG_ERR(m, "fmi2SetupExperiment: only allowed after fmi2Instantiate.");
        return fmi2Error;
    }
    m->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Model *m = (Model *)c;
    if (m == NULL) return fmi2Error;
    if (m->state != ST_INSTANTIATED) {
        LOG_ERR(m, "fmi2EnterInitializationMode: illegal call sequence.");
        return fmi2Error;
    }
    m->state = ST_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Model *m = (Model *)c;
    if (m == NULL) return fmi2Error;
    if (m->state != ST_INIT) {
        LOG_ERR(m, "fmi2ExitInitializationMode: illegal call sequence.");
        return fmi2Error;
    }
    if (check_cross_constraints(m) != fmi2OK) return fmi2Error;
    m->state = ST_STEP;
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Model *m = (Model *)c;
    if (m == NULL) return fmi2Error;
    m->state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Model *m = (Model *)c;
    int k;
    if (m == NULL) return fmi2Error;
    for (k = 0; k < N_PARAMS; ++k) m->p[k] = PARAM_START[k];
    for (k = 0; k < N_INPUTS; ++k) m->in[k] = 0.0;
    m->time = 0.0;
    m->dirty = 1;
    m->state = ST_INSTANTIATED;
    return fmi2OK;
}

/* ---- getters / setters -------------------------------------------------- */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Model *m = (Model *)c;
    size_t i;
    if (m == NULL) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    for (i = 0; i < nvr; ++i) {
        const fmi2ValueReference r = vr[i];
        if (r <= VR_FN) {
            value[i] = m->in[r];
        } else if (r >= VR_FX && r <= VR_MZ) {
            if (m->dirty) {
                box_friction_eval(m->p, m->in, m->out);
                m->dirty = 0;
            }
            value[i] = m->out[r - VR_FX];
        } else if (r >= VR_MU_S && r <= VR_HEIGHT) {
            value[i] = m->p[r - VR_MU_S];
        } else {
            LOG_ERR(m, "fmi2GetReal: unknown value reference %u.", (unsigned)r);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Model *m = (Model *)c;
    size_t i;
    if (m == NULL) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    for (i = 0; i < nvr; ++i) {
        const fmi2ValueReference r = vr[i];
        const double v = value[i];
        if (r <= VR_FN) {
            if (!isfinite(v)) {
                LOG_ERR(m, "Input %s rejected: value must be finite.", INPUT_NAMES[r]);
                return fmi2Error;
            }
            m->in[r] = v;
            m->dirty = 1;
        } else if (r >= VR_MU_S && r <= VR_HEIGHT) {
            const int k = (int)(r - VR_MU_S);
            const char *allowed;
            if (m->state != ST_INSTANTIATED && m->state != ST_INIT) {
                LOG_ERR(m, "Parameter %s has variability fixed: it can only be set before "
                           "fmi2ExitInitializationMode.", PARAM_NAMES[k]);
                return fmi2Error;
            }
            allowed = param_range_violation(k, v);
            if (allowed != NULL) {
                LOG_ERR(m, "Parameter %s = %.17g rejected: allowed range is %s.", PARAM_NAMES[k], v, allowed);
                return fmi2Error;
            }
            m->p[k] = v;
            m->dirty = 1;
        } else if (r >= VR_FX && r <= VR_MZ) {
            LOG_ERR(m, "fmi2SetReal: value reference %u is an output and cannot be set.", (unsigned)r);
            return fmi2Error;
        } else {
            LOG_ERR(m, "fmi2SetReal: unknown value reference %u.", (unsigned)r);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2GetInteger: the model has no Integer variables.");
    return fmi2Error;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2GetBoolean: the model has no Boolean variables.");
    return fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2GetString: the model has no String variables.");
    return fmi2Error;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2SetInteger: the model has no Integer variables.");
    return fmi2Error;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2SetBoolean: the model has no Boolean variables.");
    return fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR((Model *)c, "fmi2SetString: the model has no String variables.");
    return fmi2Error;
}

/* ---- FMU state / derivatives: not supported (declared in modelDescription) */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s; LOG_ERR((Model *)c, "fmi2GetFMUstate is not supported."); return fmi2Error;
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    (void)s; LOG_ERR((Model *)c, "fmi2SetFMUstate is not supported."); return fmi2Error;
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s; LOG_ERR((Model *)c, "fmi2FreeFMUstate is not supported."); return fmi2Error;
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size) {
    (void)s; (void)size; LOG_ERR((Model *)c, "fmi2SerializedFMUstateSize is not supported."); return fmi2Error;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size) {
    (void)s; (void)b; (void)size; LOG_ERR((Model *)c, "fmi2SerializeFMUstate is not supported."); return fmi2Error;
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s) {
    (void)s; (void)b; (void)size; LOG_ERR((Model *)c, "fmi2DeSerializeFMUstate is not supported."); return fmi2Error;
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vU[], size_t nU,
                                        const fmi2ValueReference vK[], size_t nK,
                                        const fmi2Real dvK[], fmi2Real dvU[]) {
    (void)vU; (void)nU; (void)vK; (void)nK; (void)dvK; (void)dvU;
    LOG_ERR((Model *)c, "fmi2GetDirectionalDerivative is not supported.");
    return fmi2Error;
}

/* ---- Co-Simulation ------------------------------------------------------ */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    LOG_ERR((Model *)c, "fmi2SetRealInputDerivatives is not supported.");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    LOG_ERR((Model *)c, "fmi2GetRealOutputDerivatives is not supported.");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Model *m = (Model *)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (m == NULL) return fmi2Error;
    if (m->state != ST_STEP) {
        LOG_ERR(m, "fmi2DoStep: only allowed after fmi2ExitInitializationMode.");
        return fmi2Error;
    }
    if (communicationStepSize < 0.0) {
        LOG_ERR(m, "fmi2DoStep: negative communication step size.");
        return fmi2Error;
    }
    if (m->dirty) {
        box_friction_eval(m->p, m->in, m->out);
        m->dirty = 0;
    }
    m->time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    LOG_ERR((Model *)c, "fmi2CancelStep: doStep never returns fmi2Pending.");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    LOG_ERR((Model *)c, "fmi2GetStatus: doStep never returns fmi2Pending.");
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Model *m = (Model *)c;
    if (m == NULL || value == NULL) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = m->time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    Model *m = (Model *)c;
    if (m == NULL || value == NULL) return fmi2Error;
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}
