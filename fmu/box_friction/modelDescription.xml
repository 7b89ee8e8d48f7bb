<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="BoxFriction"
  guid="{5b7f3c1e-2a94-4d6b-8e0f-b0c5f1a7d2e3}"
  description="Box-ground friction: regularised Coulomb + Stribeck + viscous friction distributed uniformly over a rectangular footprint (8x8 Gauss-Legendre quadrature). Forces and moments in the box frame, about the box CoM."
  author="kinopush"
  version="1.0.0"
  copyright="kinopush"
  license="BSD-3-Clause"
  generationTool="kinopush.fmu.build"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="BoxFriction"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="false"
    canSerializeFMUstate="false"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="box_friction.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="rad/s"><BaseUnit s="-1" rad="1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N.m"><BaseUnit kg="1" m="2" s="-2"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logStatusError" description="Errors (always reported, independent of loggingOn)"/>
    <Category name="logAll" description="All messages"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="2" stepSize="0.001"/>

  <ModelVariables>
    <!-- index 1..4: inputs -->
    <ScalarVariable name="vx" valueReference="0" causality="input" variability="continuous"
                    description="Box CoM velocity along box x (forward), box frame">
      <Real unit="m/s" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="vy" valueReference="1" causality="input" variability="continuous"
                    description="Box CoM velocity along box y (left), box frame">
      <Real unit="m/s" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="wz" valueReference="2" causality="input" variability="continuous"
                    description="Box yaw rate about the vertical axis">
      <Real unit="rad/s" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="fn" valueReference="3" causality="input" variability="continuous"
                    description="Normal force from the ground on the box (negative values are treated as 0)">
      <Real unit="N" min="0" start="0"/>
    </ScalarVariable>
    <!-- index 5..9: outputs -->
    <ScalarVariable name="fx" valueReference="10" causality="output" variability="continuous" initial="calculated"
                    description="Ground friction force on the box along box x">
      <Real unit="N"/>
    </ScalarVariable>
    <ScalarVariable name="fy" valueReference="11" causality="output" variability="continuous" initial="calculated"
                    description="Ground friction force on the box along box y">
      <Real unit="N"/>
    </ScalarVariable>
    <ScalarVariable name="mx" valueReference="12" causality="output" variability="continuous" initial="calculated"
                    description="Friction moment about box x through the CoM: (height/2)*fy">
      <Real unit="N.m"/>
    </ScalarVariable>
    <ScalarVariable name="my" valueReference="13" causality="output" variability="continuous" initial="calculated"
                    description="Friction moment about box y through the CoM: -(height/2)*fx">
      <Real unit="N.m"/>
    </ScalarVariable>
    <ScalarVariable name="mz" valueReference="14" causality="output" variability="continuous" initial="calculated"
                    description="Torsional friction moment about the vertical axis through the CoM">
      <Real unit="N.m"/>
    </ScalarVariable>
    <!-- index 10..17: parameters (variability fixed: set before fmi2ExitInitializationMode) -->
    <ScalarVariable name="mu_s" valueReference="20" causality="parameter" variability="fixed" initial="exact"
                    description="Static friction coefficient, 0 &lt; mu_s &lt;= 2 (lower bound exclusive)">
      <Real unit="1" min="0" max="2" start="0.6"/>
    </ScalarVariable>
    <ScalarVariable name="mu_k" valueReference="21" causality="parameter" variability="fixed" initial="exact"
                    description="Kinetic friction coefficient, 0 &lt; mu_k &lt;= mu_s (lower bound exclusive; mu_k &lt;= mu_s checked at fmi2ExitInitializationMode)">
      <Real unit="1" min="0" max="2" start="0.5"/>
    </ScalarVariable>
    <ScalarVariable name="v_stribeck" valueReference="22" causality="parameter" variability="fixed" initial="exact"
                    description="Stribeck velocity, &gt; 0">
      <Real unit="m/s" min="0" start="0.05"/>
    </ScalarVariable>
    <ScalarVariable name="v_eps" valueReference="23" causality="parameter" variability="fixed" initial="exact"
                    description="Coulomb regularisation velocity, &gt; 0">
      <Real unit="m/s" min="0" start="0.001"/>
    </ScalarVariable>
    <ScalarVariable name="c_visc" valueReference="24" causality="parameter" variability="fixed" initial="exact"
                    description="Viscous friction coefficient (whole footprint), &gt;= 0">
      <Real unit="N.s/m" min="0" start="5"/>
    </ScalarVariable>
    <ScalarVariable name="length" valueReference="25" causality="parameter" variability="fixed" initial="exact"
                    description="Footprint size along box x, &gt; 0">
      <Real unit="m" min="0" start="0.5"/>
    </ScalarVariable>
    <ScalarVariable name="width" valueReference="26" causality="parameter" variability="fixed" initial="exact"
                    description="Footprint size along box y, &gt; 0">
      <Real unit="m" min="0" start="0.4"/>
    </ScalarVariable>
    <ScalarVariable name="height" valueReference="27" causality="parameter" variability="fixed" initial="exact"
                    description="Box height, &gt; 0 (CoM at height/2)">
      <Real unit="m" min="0" start="0.4"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="5" dependencies="1 2 3 4" dependenciesKind="dependent dependent dependent dependent"/>
      <Unknown index="6" dependencies="1 2 3 4" dependenciesKind="dependent dependent dependent dependent"/>
      <Unknown index="7" dependencies="1 2 3 4" dependenciesKind="dependent dependent dependent dependent"/>
      <Unknown index="8" dependencies="1 2 3 4" dependenciesKind="dependent dependent dependent dependent"/>
      <Unknown index="9" dependencies="1 2 3 4" dependenciesKind="dependent dependent dependent dependent"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="5" dependencies="1 2 3 4 10 11 12 13 14 15 16 17"/>
      <Unknown index="6" dependencies="1 2 3 4 10 11 12 13 14 15 16 17"/>
      <Unknown index="7" dependencies="1 2 3 4 10 11 12 13 14 15 16 17"/>
      <Unknown index="8" dependencies="1 2 3 4 10 11 12 13 14 15 16 17"/>
      <Unknown index="9" dependencies="1 2 3 4 10 11 12 13 14 15 16 17"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
